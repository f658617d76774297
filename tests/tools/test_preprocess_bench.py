"""python -m pipelines.tools.preprocess_bench at a tiny scale (2 Lyft scenes and 1 nuPlan log at 1x; 1x and 2x;
one repetition): the report's counts are those of the generated releases read independently, its byte counts
those of the files on disk, its rates and growth ratios the quotients of its own medians, its peak memory the
converter's own (not the memory of the process that started it), and a smaller nuPlan size is exactly what
the writer gives for that many logs."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import sqlite3
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

from pipelines.sample import simulate as simulate_module
from pipelines.sample.nuplan_log_writer import write_nuplan
from pipelines.tools import preprocess_bench

ARGS = ["--lyft-scenes", "2", "--nuplan-logs", "1", "--scales", "1", "2", "--repetitions", "1"]


def files_bytes(root: Path, skip_underscored: bool = False) -> int:
    """Bytes of the files under ``root``; ``skip_underscored``: not under its ``_*`` entries (the driver's own)."""
    return sum(p.stat().st_size for p in root.rglob("*")
               if p.is_file() and not (skip_underscored and p.relative_to(root).parts[0].startswith("_")))


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """Run the benchmark's command line once with this process holding ~600 MB, so that a peak RSS measured
    through a fork of this process would show it."""
    tmp = tmp_path_factory.mktemp("preprocess_bench")
    cities = []

    def keep(config, *args, **kwargs):
        cities.append(original(config, *args, **kwargs))
        return cities[-1]

    original = simulate_module.simulate
    simulate_module.simulate = keep
    ballast = np.ones(600 * 2**20 // 8)  # touched: resident
    stdout = io.StringIO()
    try:
        with contextlib.redirect_stdout(stdout):
            status = preprocess_bench.main([*ARGS, "--work", str(tmp / "work"), "--out", str(tmp / "report.json")])
    finally:
        simulate_module.simulate = original
    del ballast
    assert status == 0
    lines = [json.loads(line) for line in stdout.getvalue().splitlines()]
    return tmp / "work", json.loads((tmp / "report.json").read_text()), cities[0], lines


def test_one_line_per_size_then_the_growth(bench):
    _, report, _, lines = bench
    assert [line["benchmark"] for line in lines] == ["preprocess_at_scale"] * 3
    assert [line.get("scale") for line in lines] == [1, 2, None] and lines[2]["growth"] == report["growth"]
    for line, size in zip(lines, report["sizes"], strict=False):
        for name in ("lyft", "nuplan"):
            assert line[name]["wall_s"]["median"] == size[name]["wall_s"]["median"]
            assert line[name]["frames_per_s_per_worker"] == size[name]["frames_per_s_per_worker"]
    assert [s["scale"] for s in report["sizes"]] == [1, 2]
    assert report["plan"]["repetitions"] == 1 and report["growth"]["to_scale"] == 2
    for size in report["sizes"]:
        for name in ("lyft", "nuplan"):
            d = size[name]
            assert len(d["wall_s"]["runs"]) == 1 == len(d["peak_rss_mb"]["runs"])
            assert d["wall_s"]["min"] <= d["wall_s"]["median"] <= d["wall_s"]["max"]
            assert set(d["stages_s"]) == {"startup_and_plan_s", "map_units_s", "scene_units_s", "manifests_s",
                                          "exit_s"}
            # the stages add up to the wall time (start-up to exit), to file-time resolution
            assert sum(v["median"] for v in d["stages_s"].values()) == pytest.approx(d["wall_s"]["median"], abs=0.05)
            assert d["stages_s"]["scene_units_s"]["median"] > 0 and d["stages_s"]["map_units_s"]["median"] > 0


def test_frames_are_those_of_the_generated_releases(bench):
    work, report, _, _ = bench
    for size in report["sizes"]:
        k = size["scale"]
        lyft, nuplan = size["lyft"], size["nuplan"]
        zarr_root = zarr.open_group(str(work / "sources" / f"{k}x" / "lyft" / "scenes" / "train.zarr"), mode="r")
        intervals = zarr_root["scenes"]["frame_index_interval"]
        assert len(intervals) == lyft["scenes"] == 2 * k
        assert lyft["source_frames"] == int(intervals[-1, 1]) == len(zarr_root["frames"])
        logs = sorted((work / "sources" / f"{k}x" / "nuplan" / "nuplan-v1.1" / "splits" / "mini").glob("*.db"))
        assert len(logs) == nuplan["logs"] == k
        lidar_pc = 0
        for db in logs:
            with sqlite3.connect(db) as conn:
                lidar_pc += conn.execute("SELECT COUNT(*) FROM lidar_pc").fetchone()[0]
        assert nuplan["source_frames"] == lidar_pc > 0
        for name, d in (("lyft", lyft), ("nuplan", nuplan)):
            split = work / f"shards-{k}x" / name / ("train" if name == "lyft" else "mini")
            rows = sum(pq.read_metadata(p).num_rows for p in (split / "frames").glob("*.parquet"))
            assert d["stored_frames"] == rows > 0
    assert report["sizes"][1]["lyft"]["source_frames"] > report["sizes"][0]["lyft"]["source_frames"]


def test_bytes_are_the_files_on_disk(bench):
    work, report, _, _ = bench
    for size in report["sizes"]:
        k = size["scale"]
        for name, split in (("lyft", "train"), ("nuplan", "mini")):
            d, shards = size[name], work / f"shards-{k}x" / name
            assert d["shard_bytes"] == files_bytes(shards, skip_underscored=True)
            assert d["scene_shard_bytes"] == files_bytes(shards / split)
            source = work / "sources" / f"{k}x" / name
            if name == "lyft":
                scenes = files_bytes(source / "scenes" / "train.zarr")
                maps = sum((source / f).stat().st_size for f in ("semantic_map/semantic_map.pb", "meta.json"))
            else:
                scenes = sum(p.stat().st_size for p in (source / "nuplan-v1.1" / "splits" / "mini").glob("*.db"))
                maps = sum(p.stat().st_size for p in (source / "maps").glob("*/*/map.gpkg"))
            assert (d["scene_raw_bytes"], d["raw_bytes"]) == (scenes, scenes + maps)
            assert d["shard_to_raw_bytes"] == pytest.approx(d["shard_bytes"] / d["raw_bytes"], abs=1e-4)
            assert d["scene_shard_to_raw_bytes"] == pytest.approx(d["scene_shard_bytes"] / scenes, abs=1e-4)
            assert 0 < d["shard_to_raw_bytes"] < 1


def test_rates_and_ratios_are_quotients_of_the_medians(bench):
    _, report, _, _ = bench
    one, two = report["sizes"]
    for name in ("lyft", "nuplan"):
        for d in (one[name], two[name]):
            rate = d["source_frames"] / report["plan"]["workers"] / d["wall_s"]["median"]
            # the report's walls are rounded to the ms: 1e-3 relative
            assert d["frames_per_s_per_worker"]["median"] == pytest.approx(rate, rel=1e-3)
            assert d["stored_frames_per_s_per_worker"]["median"] == pytest.approx(
                d["stored_frames"] / d["wall_s"]["median"], rel=1e-3)
        g = report["growth"][name]
        assert g["data_ratio"] == pytest.approx(two[name]["source_frames"] / one[name]["source_frames"], abs=1e-4)
        assert g["time_ratio"] == pytest.approx(two[name]["wall_s"]["median"] / one[name]["wall_s"]["median"],
                                                abs=1e-4)
        assert g["time_per_frame_ratio"] == pytest.approx(g["time_ratio"] / g["data_ratio"], abs=1e-3)
        added = two[name]["wall_s"]["median"] - one[name]["wall_s"]["median"]
        if added > 0:  # a tiny set: the larger can convert faster than the smaller on a loaded machine
            marginal = (two[name]["source_frames"] - one[name]["source_frames"]) / added
            assert g["marginal_frames_per_s_per_worker"] == pytest.approx(marginal, rel=1e-3)
            assert g["fixed_s"] == pytest.approx(
                one[name]["wall_s"]["median"] - one[name]["source_frames"] / marginal, abs=2e-3)
        assert g["rss_ratio"] == pytest.approx(two[name]["peak_rss_mb"]["median"] / one[name]["peak_rss_mb"]["median"],
                                               abs=1e-3)


def test_peak_memory_is_the_converters_own(bench):
    """This process held 600 MB more than the converter needs when it started the conversions: had the
    measurement counted the process it was forked from, every figure would be above that."""
    _, report, _, _ = bench
    assert 20 < report["startup_peak_rss_mb"]["median"] < 400
    for size in report["sizes"]:
        for name in ("lyft", "nuplan"):
            assert report["startup_peak_rss_mb"]["median"] < size[name]["peak_rss_mb"]["median"] < 550


def test_a_smaller_nuplan_size_is_what_the_writer_gives(bench, tmp_path):
    work, _, city, _ = bench
    write_nuplan(city, tmp_path / "nuplan", 1, 5, split="mini", maps=False)
    written = sorted((tmp_path / "nuplan" / "nuplan-v1.1" / "splits" / "mini").glob("*.db"))
    linked = preprocess_bench.nuplan_logs(work / "sources" / "1x" / "nuplan")
    assert [p.name for p in written] == [p.name for p in linked]
    assert [digest(p) for p in written] == [digest(p) for p in linked]
    larger = preprocess_bench.nuplan_logs(work / "sources" / "2x" / "nuplan")
    assert len(larger) == 2 and larger[0].name == linked[0].name


def test_refuses_a_plan_that_cannot_measure_growth(capsys):
    assert preprocess_bench.main(["--scales", "2", "1"]) == 1
    assert "--scales" in capsys.readouterr().err

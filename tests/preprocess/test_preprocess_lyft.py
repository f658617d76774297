"""Lyft preprocessing: values round-trip from the zarr, filters, light states, workers/shards, resume, bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import zarr
from preprocess_helpers import preprocess_config, tree_digest

from core.errors import InputError
from core.scene import LightState
from datamodules.shard_dataset import SampleIndex
from pipelines.preprocess.driver import ConversionError, run
from pipelines.preprocess.shard_reader import part_names
from pipelines.sample.generate import SampleOptions, generate
from pipelines.sample.lyft_writer import EPOCH_NS
from pipelines.sample.road_network import build_road_map
from pipelines.sample.simulate import simulate

SMALL = SampleOptions(lyft_train_scenes=3, lyft_validate_scenes=2, nuplan_logs=1, nuplan_scenes_per_log=5)


@pytest.fixture(scope="module")
def small_sample(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("small_sample")
    generate(SampleOptions(**{**SMALL.__dict__, "out": out}), progress=False)
    return out


@pytest.fixture(scope="module")
def small_city():
    return simulate(SMALL.simulation())


def lyft_config(sample: Path, out: Path, *extra: str):
    return preprocess_config("dataset=lyft", f"dataset.root={sample / 'lyft'}", f"out_dir={out}", *extra)


@pytest.fixture(scope="module")
def converted(small_sample, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    assert run(lyft_config(small_sample, out)) == 0
    return out / "lyft"


def test_frames_equal_source_ego_poses(small_sample, converted):
    z = zarr.open_group(str(small_sample / "lyft/scenes/train.zarr"), mode="r")
    frames = z["frames"][:]
    table = pd.read_parquet(converted / "train/frames").sort_values(["scene_id", "frame_index"])
    assert len(table) == len(frames)
    np.testing.assert_array_equal(table[["ego_x", "ego_y"]].to_numpy(), frames["ego_translation"][:, :2])
    rot = frames["ego_rotation"]
    np.testing.assert_allclose(table["ego_yaw"].to_numpy(), np.arctan2(rot[:, 1, 0], rot[:, 0, 0]), atol=1e-12)
    assert table["timestamp_ns"].dtype == np.int64
    np.testing.assert_array_equal(table["timestamp_ns"].to_numpy(), frames["timestamp"])


def test_agents_round_trip_and_label_filter(small_sample, converted):
    z = zarr.open_group(str(small_sample / "lyft/scenes/train.zarr"), mode="r")
    agents, frames = z["agents"][:], z["frames"][:]
    kept = agents["label_probabilities"][:, 3:16].sum(axis=1) > 0.5
    table = pd.read_parquet(converted / "train/agents")
    assert len(table) == kept.sum() and kept.sum() < len(agents)  # UNKNOWNs were dropped
    scene0 = z["scenes"][0]["frame_index_interval"]
    a0, a1 = frames["agent_index_interval"][scene0[0]][0], frames["agent_index_interval"][scene0[1] - 1][1]
    src = agents[a0:a1][kept[a0:a1]]
    track = int(src["track_id"][0])
    ours = table[(table.scene_id == "train/000000") & (table.track_id == track)].sort_values("frame_index")
    np.testing.assert_array_equal(ours[["x", "y"]].to_numpy(), src["centroid"][src["track_id"] == track])


def test_light_states_follow_the_simulated_signals(converted, small_city):
    lights = pd.read_parquet(converted / "train/traffic_lights")
    frames = pd.read_parquet(converted / "train/frames")
    merged = lights.merge(frames, on=["scene_id", "frame_index"])
    lanes = small_city.road_map.lanes
    colour = {0: LightState.GREEN, 1: LightState.YELLOW, 2: LightState.RED}
    times = (merged["timestamp_ns"].to_numpy() - EPOCH_NS) * 1e-9
    states = small_city.signal_state_at(times)
    column = {sid: k for k, sid in enumerate(small_city.signal_ids)}
    expected = [colour[int(states[i, column[lanes[lane].signal_id]])] for i, lane in enumerate(merged["lane_id"])]
    assert len(merged) > 100
    np.testing.assert_array_equal(merged["state"].to_numpy(), expected)


def test_maps_and_manifest(converted, small_sample):
    lanes = pd.read_parquet(converted / "maps/lanes")
    assert len(lanes) == len(build_road_map().lanes) and all(len(c) == 40 for c in lanes["center_xy"])
    manifest = json.loads((converted / "train/manifest.json").read_text())
    assert manifest["complete"] and manifest["rows"]["frames"] == manifest["frames"] > 0
    source = manifest["sources"][0]
    assert source["path"].endswith("train.zarr") and len(source["sha256"]) == 64 and source["size"] > 0


def test_identical_output_for_one_or_two_workers_and_shards(small_sample, converted, tmp_path):
    reference = tree_digest(converted)
    assert run(lyft_config(small_sample, tmp_path / "w2", "num_workers=2")) == 0
    assert tree_digest(tmp_path / "w2/lyft") == reference
    for shard in (1, 0):
        run(lyft_config(small_sample, tmp_path / "s2", "num_shards=2", f"shard_index={shard}"))
    assert tree_digest(tmp_path / "s2/lyft") == reference


def test_resume_after_a_killed_run(small_sample, converted, tmp_path):
    """SIGKILL mid-run, then rerun: the output equals an uninterrupted run and finished units are kept."""
    cmd = [sys.executable, "-m", "pipelines.preprocess", "dataset=lyft", f"dataset.root={small_sample / 'lyft'}",
           f"out_dir={tmp_path}", "progress=false", f"hydra.sweep.dir={tmp_path / 'hydra'}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    records = tmp_path / "lyft/_units"
    deadline = time.time() + 120
    while time.time() < deadline and not (records.exists() and any(records.glob("*.json"))):
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = {p.name: p.stat().st_mtime_ns for p in records.glob("*.json")}
    assert done_before  # something had finished before the kill
    subprocess.run(cmd, check=True, capture_output=True)
    assert tree_digest(tmp_path / "lyft") == tree_digest(converted)
    for name, mtime in done_before.items():
        assert (records / name).stat().st_mtime_ns == mtime  # not redone


def _copy_lyft(sample: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "lyft"
    shutil.copytree(sample / "lyft", dst)
    return dst


def test_corrupt_chunk_skips_only_its_scenes(small_sample, tmp_path):
    """Every scene of validate touches the chunk: validate is lost (an error), train is still converted."""
    root = _copy_lyft(small_sample, tmp_path)
    chunk = root / "scenes/validate.zarr/agents/0"
    chunk.write_bytes(chunk.read_bytes()[:100])  # truncated
    cfg = preprocess_config("dataset=lyft", f"dataset.root={root}", f"out_dir={tmp_path / 'out'}")
    with pytest.raises(InputError, match="split 'validate' lost"):
        run(cfg)
    manifest = json.loads((tmp_path / "out/lyft/validate/manifest.json").read_text())
    assert manifest["frames"] == 0 and len(manifest["skipped"]) == 2
    assert not manifest["complete"] and "unreadable" in manifest["lost"]
    assert all("validate.zarr" in reason and "unreadable" in reason for _, reason in manifest["skipped"])
    assert json.loads((tmp_path / "out/lyft/train/manifest.json").read_text())["frames"] > 0
    with pytest.raises(ConversionError, match="unreadable"):
        run(preprocess_config("dataset=lyft", f"dataset.root={root}", f"out_dir={tmp_path / 'o2'}",
                              "on_error=raise"))


def test_wrong_dtype_is_reported_with_the_file(small_sample, tmp_path):
    root = _copy_lyft(small_sample, tmp_path)
    meta_path = root / "scenes/train.zarr/frames/.zarray"
    meta = json.loads(meta_path.read_text())
    meta["dtype"] = [f if f[0] != "timestamp" else ["timestamp", "<i4"] for f in meta["dtype"]]
    meta_path.write_text(json.dumps(meta))
    cfg = preprocess_config("dataset=lyft", f"dataset.root={root}", f"out_dir={tmp_path / 'out'}")
    with pytest.raises(InputError, match="split 'train' lost.*train.zarr.*dtype"):
        run(cfg)  # a whole split lost is a failure, not a success
    manifest = json.loads((tmp_path / "out/lyft/train/manifest.json").read_text())
    assert not manifest["complete"] and "dtype" in manifest["lost"] and manifest["parts"] == []
    skipped = manifest["skipped"]
    assert len(skipped) == 1 and "train.zarr" in skipped[0][1] and "dtype" in skipped[0][1]
    assert json.loads((tmp_path / "out/lyft/validate/manifest.json").read_text())["frames"] > 0  # still converts


def test_nan_poses_and_short_scenes_are_skipped(small_sample, tmp_path):
    root = _copy_lyft(small_sample, tmp_path)
    z = zarr.open_group(str(root / "scenes/train.zarr"), mode="r+")
    start = int(z["scenes"][1]["frame_index_interval"][0])
    frames = z["frames"][start:start + 1]
    frames["ego_translation"][0, 0] = np.nan
    z["frames"][start:start + 1] = frames
    cfg = preprocess_config("dataset=lyft", f"dataset.root={root}", f"out_dir={tmp_path / 'out'}")
    assert run(cfg) == 0
    skipped = json.loads((tmp_path / "out/lyft/train/manifest.json").read_text())["skipped"]
    assert [s[0] for s in skipped] == ["train/000001"] and "NaN or inf" in skipped[0][1]
    cfg = preprocess_config("dataset=lyft", f"dataset.root={root}", f"out_dir={tmp_path / 'short'}",
                            "features.history_frames=400")
    with pytest.raises(InputError, match="split 'train' lost.*split 'validate' lost"):
        run(cfg)  # nothing could be converted
    skipped = json.loads((tmp_path / "short/lyft/validate/manifest.json").read_text())["skipped"]
    assert skipped and all("fewer than history + future" in reason for _, reason in skipped)


def test_missing_map(small_sample, tmp_path):
    missing = tmp_path / "nowhere/semantic_map.pb"
    cfg = lyft_config(small_sample, tmp_path / "a", f"dataset.map_path={missing}")
    with pytest.raises(ValueError, match=f"missing map: no semantic map at {missing}"):
        run(cfg)
    cfg = lyft_config(small_sample, tmp_path / "b", f"dataset.map_path={missing}", "dataset.allow_missing_map=true")
    assert run(cfg) == 0
    assert len(pd.read_parquet(tmp_path / "b/lyft/maps/lanes")) == 0
    assert len(pd.read_parquet(tmp_path / "b/lyft/train/frames")) > 0
    skipped = json.loads((tmp_path / "b/lyft/maps/manifest.json").read_text())["skipped"]
    assert skipped == [[str(missing), f"{missing}: no semantic map (dataset.allow_missing_map=true: converted "
                                      "with empty map polylines)"]]  # said and recorded, not silent


def test_command_line_errors_are_one_line(small_sample, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipelines.preprocess", "dataset=lyft",
                           f"dataset.root={small_sample / 'lyft'}", f"dataset.map_path={tmp_path / 'x.pb'}",
                           f"out_dir={tmp_path}", f"hydra.sweep.dir={tmp_path / 'hydra'}"],
                          capture_output=True, text=True)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert f"error: missing map: no semantic map at {tmp_path / 'x.pb'}" in proc.stderr


def reader_frames(split_dir: Path) -> int:
    """Frames the training reader sees in a split."""
    return sum(sum(part) for part in SampleIndex.scan(split_dir).frames)


def test_a_split_gone_bad_is_not_read_from_its_old_parts(small_sample, tmp_path):
    """Convert, then a frames chunk of validate goes bad and preprocessing is rerun: validate is lost (an
    error, recorded), its old parts are removed and no reader reads them; train is unchanged."""
    root = _copy_lyft(small_sample, tmp_path)
    cfg = preprocess_config("dataset=lyft", f"dataset.root={root}", f"out_dir={tmp_path / 'out'}")
    assert run(cfg) == 0
    out = tmp_path / "out/lyft"
    assert reader_frames(out / "validate") > 0
    chunk = root / "scenes/validate.zarr/frames/0"
    chunk.write_bytes(chunk.read_bytes()[:100])
    with pytest.raises(InputError, match="split 'validate' lost.*validate.zarr: unreadable data"):
        run(cfg)
    manifest = json.loads((out / "validate/manifest.json").read_text())
    assert manifest["frames"] == 0 and manifest["parts"] == [] and not manifest["complete"]
    assert not list((out / "validate").glob("*/part-*.parquet"))  # on disk what the manifest says
    with pytest.raises(InputError, match="preprocessing lost this split"):
        part_names(out / "validate")
    train = json.loads((out / "train/manifest.json").read_text())
    assert reader_frames(out / "train") == train["frames"] > 0


def test_corrupt_scenes_chunk_is_one_line(small_sample, tmp_path):
    root = _copy_lyft(small_sample, tmp_path)
    chunk = root / "scenes/train.zarr/scenes/0"
    chunk.write_bytes(chunk.read_bytes()[:20])
    proc = subprocess.run([sys.executable, "-m", "pipelines.preprocess", "dataset=lyft", f"dataset.root={root}",
                           f"out_dir={tmp_path / 'out'}", "progress=false", f"hydra.sweep.dir={tmp_path / 'hydra'}"],
                          capture_output=True, text=True)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: split 'train' lost") and f"{root / 'scenes/train.zarr'}: unreadable scenes" in last
    assert last.endswith("(dataset=lyft)")

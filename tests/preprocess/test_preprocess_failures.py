"""Preprocessing on bad input (docs/failure-modes.md): config names that are paths, a reader that trusts only
the manifest, one dataset failing in the two-dataset sweep, an out_dir that cannot be written."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from preprocess_helpers import preprocess_config

from core.errors import InputError
from datamodules.shard_dataset import SampleIndex
from pipelines.preprocess.driver import run
from pipelines.preprocess.shard_reader import load_maps, part_names

REPO = Path(__file__).resolve().parents[2]


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("NUPLAN_DATA_ROOT", "NUPLAN_MAPS_ROOT")}
    env["PYTHONPATH"] = str(REPO)
    return subprocess.run([sys.executable, "-m", "pipelines.preprocess", "progress=false", *args],
                          capture_output=True, text=True, cwd=cwd, env=env)


def _last_line(proc: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize(("setting", "value"), [
    ("splits", ["../../escaped"]), ("splits", ["train", "a/b"]), ("splits", [".."]), ("splits", [""]),
    ("splits", ["<absolute>"]), ("splits", ["a\\b"]), ("splits", ["maps"]), ("name", "../lyft")])
def test_config_names_are_names_not_paths(shards, tmp_path, setting, value):
    cfg = preprocess_config("dataset=lyft", f"dataset.root={shards.parent / 'sample/lyft'}",
                            f"out_dir={tmp_path / 'a/b/out'}")
    absolute = str(tmp_path / "absolute")  # under tmp_path: the unfixed driver writes there
    cfg.dataset[setting] = [absolute if v == "<absolute>" else v for v in value] if setting == "splits" else value
    with pytest.raises(InputError, match=f"^dataset.{setting}: "):
        run(cfg)
    assert list(tmp_path.rglob("*")) == []  # nothing written, inside out_dir or outside it


def test_the_reader_reads_only_the_manifests_parts(shards, tmp_path):
    out = tmp_path / "lyft"
    shutil.copytree(shards / "lyft", out)
    split = out / "train"
    manifest = json.loads((split / "manifest.json").read_text())
    (name,) = [p.name for p in (split / "frames").glob("part-*.parquet")]  # one unit in the small sample
    for table in ("scenes", "frames", "agents", "traffic_lights"):  # a stray part: a unit no longer planned
        shutil.copy(split / table / name, split / table / "part-train-b09999.parquet")
    for table in ("lanes", "crosswalks"):
        for part in (out / "maps" / table).glob("part-*.parquet"):
            shutil.copy(part, part.with_name("part-map-stale.parquet"))
    index = SampleIndex.scan(split)
    assert index.parts == (name,) and sum(map(sum, index.frames)) == manifest["frames"]
    lanes = json.loads((out / "maps/manifest.json").read_text())["rows"]["lanes"]
    assert [len(m.lane_has_light) for m in load_maps(out, 20, 13).values()] == [lanes]
    (split / "agents" / name).unlink()
    with pytest.raises(InputError, match=f"{split / 'agents' / name}: listed in .*manifest.json but missing"):
        part_names(split)
    del manifest["parts"]
    (split / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="lists no part files"):
        part_names(split)


def test_rerun_removes_parts_the_manifest_does_not_list(shards, tmp_path):
    sample = tmp_path / "lyft"
    shutil.copytree(shards.parent / "sample/lyft", sample)
    cfg = preprocess_config("dataset=lyft", f"dataset.root={sample}", f"out_dir={tmp_path / 'out'}")
    assert run(cfg) == 0
    stray = tmp_path / "out/lyft/train/frames/part-train-b09999.parquet"
    shutil.copy(next(stray.parent.glob("part-*.parquet")), stray)
    listed = next((tmp_path / "out/lyft/validate/agents").glob("part-*.parquet"))
    listed.unlink()
    assert run(cfg) == 0
    assert not stray.exists() and listed.is_file()  # the stray part removed, the missing one converted again


def test_one_failing_dataset_does_not_stop_the_other(shards, tmp_path):
    """The two-dataset sweep with a broken Lyft: nuPlan is still converted, then exit 1 naming lyft."""
    data = tmp_path / "data/sample"
    shutil.copytree(shards.parent / "sample/lyft", data / "lyft")
    (data / "lyft/semantic_map/semantic_map.pb").unlink()
    (data / "nuplan").symlink_to(shards.parent / "sample/nuplan")
    proc = _cli(f"hydra.sweep.dir={tmp_path / 'hydra'}", cwd=tmp_path)
    assert proc.returncode == 1
    assert json.loads((tmp_path / "data/shards/nuplan/mini/manifest.json").read_text())["frames"] > 0
    assert not (tmp_path / "data/shards/lyft").exists()
    last = _last_line(proc)
    assert last.startswith("error: missing map: no semantic map at ") and last.endswith("(dataset=lyft)")
    assert "nuplan" not in last


def test_an_out_dir_that_cannot_be_created_is_one_line(shards, tmp_path):
    """Fails as root too: a folder cannot be made under a regular file."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    proc = _cli("dataset=lyft", f"dataset.root={shards.parent / 'sample/lyft'}", f"out_dir={blocker / 'x'}",
                f"hydra.sweep.dir={tmp_path / 'hydra'}")
    assert proc.returncode == 1
    assert _last_line(proc).startswith(f"error: out_dir={blocker / 'x'}: cannot write under {blocker / 'x/lyft'} (")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder (the case above fails as root)")
def test_a_read_only_out_dir_is_one_line(shards, tmp_path):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        proc = _cli("dataset=lyft", f"dataset.root={shards.parent / 'sample/lyft'}", f"out_dir={out}",
                    f"hydra.sweep.dir={tmp_path / 'hydra'}")
    finally:
        out.chmod(0o755)
    assert proc.returncode == 1
    assert _last_line(proc).startswith(f"error: out_dir={out}: cannot write under {out / 'lyft'} (Permission denied)")

"""nuPlan preprocessing through the driver: frames vs the source log, logs spread over maps, bad input."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from preprocess_helpers import preprocess_config, tree_digest

from core.errors import InputError
from datamodules.shard_dataset import SampleIndex
from pipelines.preprocess.driver import ConversionError, run
from pipelines.sample.generate import SampleOptions, generate


@pytest.fixture(scope="module")
def nuplan_sample(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("nuplan_sample")
    generate(SampleOptions(lyft_train_scenes=1, lyft_validate_scenes=0, nuplan_logs=2, nuplan_scenes_per_log=5,
                           out=out), progress=False)
    return out / "nuplan"


def nuplan_config(root: Path, out: Path, *extra: str):
    return preprocess_config("dataset=nuplan", f"dataset.root={root}", f"dataset.maps_root={root / 'maps'}",
                             f"out_dir={out}", *extra)


@pytest.fixture(scope="module")
def converted(nuplan_sample, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("nuplan_shards")
    assert run(nuplan_config(nuplan_sample, out)) == 0
    return out / "nuplan"


def test_frames_are_the_logs_ego_poses_at_10_hz(nuplan_sample, converted):
    frames = pd.read_parquet(converted / "mini/frames")
    log = sorted((nuplan_sample / "nuplan-v1.1/splits/mini").glob("*.db"))[0]
    with sqlite3.connect(log) as conn:
        source = pd.read_sql_query(
            "SELECT lp.timestamp AS t, ep.x AS x, ep.y AS y FROM lidar_pc lp "
            "JOIN ego_pose ep ON lp.ego_pose_token = ep.token", conn)
    mine = frames[frames.scene_id.str.startswith(log.stem)]
    joined = mine.assign(t=mine.timestamp_ns // 1000).merge(source, on="t")
    assert len(joined) == len(mine) > 100
    np.testing.assert_array_equal(joined[["ego_x", "ego_y"]].to_numpy(), joined[["x", "y"]].to_numpy())
    steps = mine.groupby("scene_id")["timestamp_ns"].apply(lambda s: np.median(np.diff(np.sort(s.to_numpy()))))
    np.testing.assert_allclose(steps.to_numpy(), 100e6, rtol=0.02)


def test_each_log_uses_its_own_map(converted):
    scenes = pd.read_parquet(converted / "mini/scenes")
    lanes = pd.read_parquet(converted / "maps/lanes")
    assert scenes.map_id.nunique() == 2  # two logs on two different maps
    assert set(scenes.map_id) <= set(lanes.map_id)
    for map_id, group in scenes.groupby("map_id"):
        pts = np.concatenate([np.asarray(c).reshape(-1, 2) for c in lanes[lanes.map_id == map_id].center_xy])
        goals = group[["goal_x", "goal_y"]].to_numpy()
        nearest = np.min(np.linalg.norm(pts[None] - goals[:, None], axis=2), axis=1)
        assert nearest.max() < 1e-6  # goals are snapped onto that map's lanes (UTM frame of that map)


def test_two_workers_give_the_same_files(nuplan_sample, converted, tmp_path):
    assert run(nuplan_config(nuplan_sample, tmp_path, "num_workers=2")) == 0
    assert tree_digest(tmp_path / "nuplan") == tree_digest(converted)


def test_a_file_that_is_not_sqlite_is_skipped_with_its_reason(nuplan_sample, tmp_path):
    root = tmp_path / "nuplan"
    shutil.copytree(nuplan_sample, root)
    bad = root / "nuplan-v1.1/splits/mini/2099.01.01.00.00.00_veh-00_00000_00001.db"
    bad.write_text("this is not a database")
    assert run(nuplan_config(root, tmp_path / "out")) == 0
    manifest = json.loads((tmp_path / "out/nuplan/mini/manifest.json").read_text())
    assert [s[0] for s in manifest["skipped"]] == [str(bad)]
    assert "not a SQLite database" in manifest["skipped"][0][1]
    assert manifest["frames"] > 0
    with pytest.raises(ConversionError, match="not a SQLite database"):
        run(nuplan_config(root, tmp_path / "o2", "on_error=raise"))


def test_missing_map(nuplan_sample, tmp_path):
    root = tmp_path / "nuplan"
    shutil.copytree(nuplan_sample, root)
    gpkg = sorted(root.glob("maps/*/*/map.gpkg"))
    for path in gpkg:
        path.unlink()
    with pytest.raises(ValueError, match="missing map: .*map.gpkg: map file not found"):
        run(nuplan_config(root, tmp_path / "a"))
    assert run(nuplan_config(root, tmp_path / "b", "dataset.allow_missing_map=true")) == 0
    assert len(pd.read_parquet(tmp_path / "b/nuplan/maps/lanes")) == 0
    assert len(pd.read_parquet(tmp_path / "b/nuplan/mini/frames")) > 0


def _frames(split_dir: Path) -> tuple[int, int]:
    """(frames the manifest records, frames the training reader sees) of a split."""
    manifest = json.loads((split_dir / "manifest.json").read_text())
    return manifest["frames"], sum(sum(part) for part in SampleIndex.scan(split_dir).frames)


def test_a_corrupt_or_removed_log_is_not_read_from_its_old_part(nuplan_sample, tmp_path):
    """Convert two logs, then one is corrupted (and later removed) and preprocessing is rerun: its old part
    goes, and the reader reads what the manifest records."""
    root = tmp_path / "nuplan"
    shutil.copytree(nuplan_sample, root)
    cfg = nuplan_config(root, tmp_path / "out")
    assert run(cfg) == 0
    split = tmp_path / "out/nuplan/mini"
    both, _ = _frames(split)
    first, second = sorted((root / "nuplan-v1.1/splits/mini").glob("*.db"))
    first.write_bytes(b"corrupted" * 100)
    assert run(cfg) == 0  # one log of two skipped: recorded, the split is not lost
    manifest, read = _frames(split)
    assert 0 < manifest < both and read == manifest
    assert sorted(p.name for p in (split / "frames").glob("*.parquet")) == [f"part-mini-{second.stem}.parquet"]
    first.unlink()
    assert run(cfg) == 0
    assert _frames(split) == (manifest, manifest)


def test_a_split_without_logs_is_lost(nuplan_sample, tmp_path):
    cfg = nuplan_config(nuplan_sample, tmp_path, "dataset.splits=[mini,trainval]")
    with pytest.raises(InputError, match="split 'trainval' lost.*splits/trainval: no .db logs found"):
        run(cfg)
    lost = json.loads((tmp_path / "nuplan/trainval/manifest.json").read_text())
    assert not lost["complete"] and "no .db logs found" in lost["lost"]
    assert json.loads((tmp_path / "nuplan/mini/manifest.json").read_text())["complete"]


def test_allowed_missing_maps_root_is_said(nuplan_sample, tmp_path, caplog):
    missing = tmp_path / "no_maps"
    cfg = preprocess_config("dataset=nuplan", f"dataset.root={nuplan_sample}", f"dataset.maps_root={missing}",
                            f"out_dir={tmp_path / 'out'}", "dataset.allow_missing_map=true")
    assert run(cfg) == 0
    assert f"maps root {missing} does not exist" in caplog.text
    skipped = json.loads((tmp_path / "out/nuplan/maps/manifest.json").read_text())["skipped"]
    assert len(skipped) == 2 and all(f"maps root {missing} does not exist" in why for _, why in skipped)
    with pytest.raises(InputError, match=f"missing map: maps root {missing} does not exist"):
        run(preprocess_config("dataset=nuplan", f"dataset.root={nuplan_sample}", f"dataset.maps_root={missing}",
                              f"out_dir={tmp_path / 'o2'}"))

"""A rerun into the same output folder: the same settings keep every converted unit; a setting the shard contents
depend on (``config_hash``) reconverts every unit, and the result equals a fresh conversion under the new setting;
a setting they do not depend on (workers, another split added) keeps them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from preprocess_helpers import preprocess_config, tree_digest

from pipelines.preprocess.driver import run
from pipelines.preprocess.shard_reader import load_maps
from pipelines.sample.generate import SampleOptions, generate

TINY = SampleOptions(lyft_train_scenes=2, lyft_validate_scenes=1, nuplan_logs=1, nuplan_scenes_per_log=5)


@pytest.fixture(scope="module")
def tiny_sample(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny_sample")
    generate(SampleOptions(**{**TINY.__dict__, "out": out}), progress=False)
    return out


def convert(sample: Path, out: Path, *extra: str) -> Path:
    assert run(preprocess_config("dataset=lyft", f"dataset.root={sample / 'lyft'}", f"out_dir={out}", *extra)) == 0
    return out / "lyft"


def record_times(dataset_dir: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (dataset_dir / "_units").glob("*.json")}


def test_a_changed_setting_reconverts_and_an_unchanged_one_keeps(tiny_sample, tmp_path):
    out = convert(tiny_sample, tmp_path / "shards")
    first = record_times(out)
    assert first and all(lanes.lane_geometry.shape[1] == 20 for lanes in load_maps(out, 20, 13).values())

    convert(tiny_sample, tmp_path / "shards", "num_workers=2")  # not in config_hash: nothing redone
    assert record_times(out) == first

    convert(tiny_sample, tmp_path / "shards", "features.lane_points=8")
    again = record_times(out)
    assert again.keys() == first.keys()
    assert all(again[name] != first[name] for name in first)  # every unit converted again
    manifest = json.loads((out / "maps" / "manifest.json").read_text())
    assert manifest["config"]["features"]["lane_points"] == 8
    assert all(lanes.lane_geometry.shape[1] == 8 for lanes in load_maps(out, 8, 13).values())
    # nothing of the old setting is left: the tree equals a fresh conversion under the new one
    assert tree_digest(out) == tree_digest(convert(tiny_sample, tmp_path / "fresh", "features.lane_points=8"))


def test_adding_a_split_keeps_the_converted_ones(tiny_sample, tmp_path):
    out = convert(tiny_sample, tmp_path / "shards", "dataset.splits=[train]")
    train_only = record_times(out)
    convert(tiny_sample, tmp_path / "shards", "dataset.splits=[train,validate]")
    both = record_times(out)
    assert len(both) > len(train_only) and all(both[name] == t for name, t in train_only.items())
    assert tree_digest(out / "train") == tree_digest(convert(tiny_sample, tmp_path / "fresh") / "train")

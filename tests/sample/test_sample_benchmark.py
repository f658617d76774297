"""The benchmark splits (issue 21, item 1): another city seed than the sample's, the sample's maps byte for byte,
no log or track shared with training, and evaluate.py's ``eval_split=benchmark`` drives them like any split."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest
import zarr
from preprocess_helpers import preprocess_config
from train_helpers import eval_config

from core.config import compose_config
from core.errors import InputError
from pipelines.closed_loop.scenes import load_scenes
from pipelines.preprocess.driver import run
from pipelines.sample.benchmark import BenchmarkOptions, write_benchmark
from pipelines.sample.generate import SampleOptions

MAPS = ("lyft/semantic_map", "lyft/meta.json", "nuplan/maps")


@pytest.fixture(scope="module")
def benchmark_root(sample_root, tmp_path_factory):
    """The session sample's maps and training files, and a small benchmark written beside them."""
    root = tmp_path_factory.mktemp("benchmark")
    for part in (*MAPS, "lyft/scenes/train.zarr", "nuplan/nuplan-v1.1/splits/mini"):
        copy = shutil.copytree if (sample_root / part).is_dir() else shutil.copy
        (root / part).parent.mkdir(parents=True, exist_ok=True)
        copy(sample_root / part, root / part)
    write_benchmark(BenchmarkOptions(lyft_scenes=8, nuplan_logs=2, out=root), progress=False)
    return root


def test_the_benchmark_shares_the_maps_and_nothing_of_training(benchmark_root, sample_root):
    for part in MAPS:  # the maps are the sample's, untouched
        for path in sorted((sample_root / part).rglob("*")) if (sample_root / part).is_dir() else [sample_root / part]:
            if path.is_file():
                assert (benchmark_root / path.relative_to(sample_root)).read_bytes() == path.read_bytes(), path
    test_logs = {p.stem for p in (benchmark_root / "nuplan/nuplan-v1.1/splits/test").glob("*.db")}
    train_logs = {p.stem for p in (sample_root / "nuplan/nuplan-v1.1/splits/mini").glob("*.db")}
    listed = compose_config("train", ["dataset=nuplan"]).dataset.log_splits
    assert len(test_logs) == 2 and not test_logs & (train_logs | set(listed.train) | set(listed.val))
    # Lyft: no benchmark scene starts where a training scene does (another traffic seed: other host drives)
    train = zarr.open_group(str(sample_root / "lyft/scenes/train.zarr"), mode="r")
    test = zarr.open_group(str(benchmark_root / "lyft/scenes/test.zarr"), mode="r")
    assert test["scenes"].shape[0] == 8

    def first_poses(group) -> np.ndarray:
        first = group["scenes"]["frame_index_interval"][:, 0]
        return group["frames"].get_orthogonal_selection(first)["ego_translation"][:, :2]

    gaps = np.linalg.norm(first_poses(test)[:, None] - first_poses(train)[None], axis=-1)
    assert gaps.min() > 0.01
    assert BenchmarkOptions().seed != SampleOptions().seed


def test_the_sample_seed_and_a_missing_sample_are_refused(tmp_path):
    with pytest.raises(InputError, match="is the sample's traffic seed"):
        BenchmarkOptions(seed=SampleOptions().seed, out=tmp_path).validate()
    proc = subprocess.run([sys.executable, "-m", "pipelines.sample.benchmark", "--out", str(tmp_path), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip() == (f"error: {tmp_path / 'lyft/semantic_map/semantic_map.pb'} is missing: the "
                                   "benchmark goes beside the sample (run make sample)")


def test_the_benchmark_split_converts_and_evaluates_like_any(benchmark_root, tmp_path):
    shards = tmp_path / "shards"
    for name in ("lyft", "nuplan"):
        cfg = preprocess_config(f"dataset={name}", f"dataset.root={benchmark_root / name}", f"out_dir={shards}",
                                "dataset.splits=[test]")
        if name == "nuplan":
            cfg.dataset.maps_root = str(benchmark_root / "nuplan/maps")
        assert run(cfg) == 0
    for name, count in (("lyft", 8), ("nuplan", 10)):
        cfg = eval_config(shards, tmp_path / "eval", name, "eval_split=benchmark")
        assert cfg.split == "test" and cfg.logs is None
        scenes = load_scenes(shards / name / cfg.split, 20, 13, 10, 20, None, cfg.logs)
        assert len(scenes) == count
        with pytest.raises(InputError, match=f"num_scenes={count + 1}, but the split has {count} scenes"):
            load_scenes(shards / name / cfg.split, 20, 13, 10, 20, count + 1, cfg.logs)
    with pytest.raises(InputError, match=r"no shards at .*/lyft/validate \(converted splits there: test\)"):
        load_scenes(shards / "lyft" / "validate", 20, 13, 10, 20)

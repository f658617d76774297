"""Session fixtures: the default sample city (simulated once) and its files; a small sample converted to shards;
the train and evaluate configs on it (``cfg_train``, ``cfg_eval``); a tiny checkpoint trained on it."""

from __future__ import annotations

from dataclasses import replace
from functools import partial

import pytest
import torch
from preprocess_helpers import preprocess_config
from train_helpers import eval_config, train_config

from pipelines.preprocess.driver import run
from pipelines.sample.generate import SampleOptions, generate, write_sample
from pipelines.sample.simulate import simulate
from pipelines.training import train


@pytest.fixture(scope="session")
def sample_options(tmp_path_factory) -> SampleOptions:
    """The defaults of ``make sample``, written under a temporary root."""
    return replace(SampleOptions(), out=tmp_path_factory.mktemp("sample"))


@pytest.fixture(scope="session")
def sample_city(sample_options):
    return simulate(sample_options.simulation())


@pytest.fixture(scope="session")
def sample_root(sample_city, sample_options):
    write_sample(sample_city, sample_options)
    return sample_options.out


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny tensors: on a shared 2-core machine a second intra-op thread costs far more than it gives."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def shards(tmp_path_factory):
    """A small sample (Lyft 2 + 1 scenes, one nuPlan log of 5 scenes) converted to shards: training and
    evaluation tests share it. Returns the shards folder; the sample is beside it."""
    root = tmp_path_factory.mktemp("small_sample")
    generate(SampleOptions(lyft_train_scenes=2, lyft_validate_scenes=1, nuplan_logs=1, nuplan_scenes_per_log=5,
                           out=root / "sample"), progress=False)
    for name in ("lyft", "nuplan"):
        cfg = preprocess_config(f"dataset={name}", f"dataset.root={root / 'sample' / name}",
                                f"out_dir={root / 'shards'}")
        if name == "nuplan":
            cfg.dataset.maps_root = str(root / "sample" / name / "maps")
        assert run(cfg) == 0
    return root / "shards"


@pytest.fixture(scope="session")
def cfg_train(shards):
    """(run_dir, *overrides) -> the tiny model's train config on the small sample."""
    return partial(train_config, shards)


@pytest.fixture(scope="session")
def cfg_eval(shards):
    """(run_dir, dataset, *overrides) -> the evaluate config on the small sample."""
    return partial(eval_config, shards)


@pytest.fixture(scope="session")
def checkpoint(cfg_train, tmp_path_factory):
    """A tiny model trained for 2 steps on the small sample: its last.ckpt (beside its run's resolved config)."""
    run_dir = tmp_path_factory.mktemp("ckpt_run")
    train(cfg_train(run_dir, "trainer.max_steps=2", "trainer.val_check_interval=2", "logger=csv"))
    return run_dir / "checkpoints" / "last.ckpt"

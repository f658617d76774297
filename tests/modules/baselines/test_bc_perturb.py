"""The BC-perturb baseline end to end: trained a few steps on both samples, its checkpoint evaluated closed loop
and open loop through evaluate() (dispatched by the checkpoint), its closed-loop policy against an independent
transform of the model's trajectory, the renders, its configs and Table 1's parameter count."""

from __future__ import annotations

import math
from pathlib import Path

import baseline_checks as checks
import numpy as np
import pytest
import torch

from core.config import compose_config
from core.errors import InputError
from modules.baselines.bc_perturb import BCPerturbModule
from modules.lightning_module import PhysVarMixModule, read_checkpoint
from pipelines.closed_loop.policies import OneFramePolicy
from pipelines.evaluation import evaluate
from pipelines.registry import load_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def bc_checkpoints(cfg_train, tmp_path_factory) -> dict[str, Path]:
    """BC-perturb's tiny model trained 3 steps on each sample (the ego perturbation on): dataset -> last.ckpt."""
    return checks.train_tiny(cfg_train, tmp_path_factory, "bc_perturb")


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_bc_perturb_trains_and_its_checkpoint_names_its_policy(bc_checkpoints, dataset):
    module = checks.check_trained(bc_checkpoints[dataset], "bc_perturb", BCPerturbModule)
    assert module.hparams["inputs"]["frame"] == "ego"


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_bc_perturb_evaluates_closed_and_open_loop_by_its_checkpoint(bc_checkpoints, cfg_eval, tmp_path, dataset):
    checks.check_evaluates(bc_checkpoints[dataset], cfg_eval, tmp_path, dataset, "bc_perturb")


def test_naming_another_model_than_the_checkpoints_is_an_error(bc_checkpoints, cfg_eval, tmp_path):
    with pytest.raises(InputError, match="holds a bc_perturb model, not policy=physvarmix"):
        evaluate(cfg_eval(tmp_path, "lyft", f"ckpt={bc_checkpoints['lyft']}", "policy=physvarmix"))


def test_the_closed_loop_policy_drives_the_models_trajectory_from_the_ego_pose(bc_checkpoints, shards):
    module, scenes, inputs = checks.simulator_step(bc_checkpoints["lyft"], shards)
    np.testing.assert_allclose(inputs["ego_state0"][:, :3], 0.0, atol=1e-5)  # the frame: the ego's own pose
    plan = OneFramePolicy(module.model, 0.2).plan(inputs, 30)
    with torch.no_grad():
        local = module.model({k: torch.from_numpy(v) for k, v in inputs.items() if k != "heading"}).trajectories
    checks.check_plan_is_the_trajectory_from_the_ego_pose(plan, local, scenes)


def test_the_bev_renders_a_bc_perturb_checkpoint(bc_checkpoints, shards, tmp_path):
    checks.check_renders(bc_checkpoints["lyft"], shards, tmp_path)


def test_paper_size_has_table_1s_parameter_count(capsys):
    checks.check_paper_size("baseline/bc_perturb", 1.8e6, capsys)


def test_size_sample_cpu_sizes_the_baseline_and_still_physvarmix(tmp_path):
    cfg, datamodule = checks.sample_cpu_config("bc_perturb", tmp_path)
    assert cfg.model.inputs.causal_len == 1 and "causal" not in cfg.model
    assert cfg.datamodule.train_aggregation == "mean"
    assert datamodule.ego_perturbation.prob == 0.5 and datamodule.ego_perturbation.yaw_std == pytest.approx(math.pi / 6)
    assert datamodule.input_spec.frame == "ego" and datamodule.perturb_std == 0.0
    physvarmix = compose_config("train", ["size=sample_cpu"]).model
    assert (physvarmix.inputs.causal_len, physvarmix.inputs.causal_interval, physvarmix.causal.num_layers) == (8, 4, 1)
    assert physvarmix.transformer.d_model == 64 and "ego_perturb" not in physvarmix.inputs


def test_a_checkpoint_without_a_policy_name_is_physvarmixs_and_an_unknown_one_is_refused(checkpoint, tmp_path):
    """Checkpoints written before the name was recorded load as PhysVarMix; a name this version lacks is an error."""
    raw = read_checkpoint(checkpoint)
    assert raw.pop("policy") == "physvarmix"
    torch.save(raw, tmp_path / "old.ckpt")
    assert isinstance(load_checkpoint(tmp_path / "old.ckpt"), PhysVarMixModule)
    torch.save({**raw, "policy": "a_future_policy"}, tmp_path / "future.ckpt")
    with pytest.raises(InputError, match="a checkpoint of policy 'a_future_policy', which this version does not know"):
        load_checkpoint(tmp_path / "future.ckpt")

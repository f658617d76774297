"""The CCIL baseline end to end: trained a few steps on both samples (per position, in the perturbed goal frame),
its checkpoint evaluated closed loop and open loop through evaluate() (dispatched by the checkpoint), the
per-position rows and the loss against an independent L1, the closed-loop plan (the LQR's poses and kinematics),
the renders, its configs and Table 1's parameter count. The LQR itself: tests/modules/test_lqr.py."""

from __future__ import annotations

from pathlib import Path

import baseline_checks as checks
import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from train_helpers import TINY_BASELINES

from core.config import compose_config
from core.contract import input_spec
from core.scene import frames_per_future_step
from modules.baselines.ccil import CCILModule, CCILOutput
from modules.batch import random_batch
from pipelines.closed_loop.policies import CausalWindowPolicy
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.simulator import Simulator
from pipelines.registry import load_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def ccil_checkpoints(cfg_train, tmp_path_factory) -> dict[str, Path]:
    """CCIL's tiny model trained 3 steps on each sample: dataset -> last.ckpt."""
    return checks.train_tiny(cfg_train, tmp_path_factory, "ccil")


def tiny_module() -> CCILModule:
    cfg = compose_config("train", TINY_BASELINES["ccil"])
    return instantiate(cfg.model, _convert_="all")


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_ccil_trains_and_its_checkpoint_names_its_policy(ccil_checkpoints, dataset):
    module = checks.check_trained(ccil_checkpoints[dataset], "ccil", CCILModule)
    inputs = module.hparams["inputs"]
    assert (inputs["frame"], inputs["ego_mode"], inputs["perturb_std"]) == ("goal", "goal", 2.0)
    assert module.hparams["causal"]["train_aggregation"] == "per_position"


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_ccil_evaluates_closed_and_open_loop_by_its_checkpoint(ccil_checkpoints, cfg_eval, tmp_path, dataset):
    checks.check_evaluates(ccil_checkpoints[dataset], cfg_eval, tmp_path, dataset, "ccil")


def test_paper_size_has_table_1s_parameter_count(capsys):
    checks.check_paper_size("baseline/ccil", 1.5e6, capsys)


@pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")  # _step's logging outside a Trainer
def test_training_predicts_every_frame_and_the_loss_is_the_smoothed_trajectorys_l1():
    module = tiny_module()
    spec = module.model.inputs
    batch = random_batch(spec, 4, torch.Generator().manual_seed(0), per_position=True)
    module.train()
    loss, out = module._step(batch, "train")
    rows = 4 * spec.causal_len
    assert isinstance(out, CCILOutput) and out.trajectories.shape == (rows, 1, spec.future_steps, 3)
    assert torch.equal(out.row_mask, batch["frame_mask"].flatten())
    # independent: mean over valid (row, step) of |dx| + |dy|, plus the wrapped yaw error's mean
    target = batch["frame_target"].flatten(0, 1)
    valid = (batch["frame_target_mask"].flatten(0, 1) & out.row_mask[:, None]).double()
    pred = out.trajectories[:, 0].double()
    pos = ((pred[..., :2] - target[..., :2]).abs().sum(-1) * valid).sum() / valid.sum()
    yaw_error = torch.remainder(pred[..., 2] - target[..., 2] + torch.pi, 2 * torch.pi) - torch.pi
    yaw = (yaw_error.abs() * valid).sum() / valid.sum()
    torch.testing.assert_close(loss.double(), pos + yaw, rtol=1e-5, atol=1e-6)
    loss.backward()
    for part in (module.model.head, module.model.causal_network, module.model.scene_encoder.lane):
        grads = [p.grad for p in part.parameters()]
        assert all(g is not None and torch.isfinite(g).all() for g in grads) and any(g.abs().sum() > 0 for g in grads)
    module.eval()  # inference: the newest hidden state, one row per sample
    with torch.no_grad():
        out = module(batch)
    assert out.trajectories.shape == (4, 1, spec.future_steps, 3)
    torch.testing.assert_close(out.states, module.model.lqr.smooth(out.references, batch["ego_state0"]))


def test_the_closed_loop_plan_is_the_lqrs_trajectory_and_kinematics(ccil_checkpoints, shards):
    """The plan's poses are the LQR states in the world; its kinematics the LQR's derivatives in the world, which
    a triple integrator ties to the poses: p_{t+1} - p_t = dt (v_t + v_{t+1}) / 2 - dt^2 / 12 (a_{t+1} - a_t)."""
    module = load_checkpoint(ccil_checkpoints["lyft"])
    features = compose_config("train", []).features
    fc = input_spec(features, dict(module.hparams["inputs"]), frames_per_future_step(features))
    scenes = load_scenes(shards / "lyft" / "train", 20, 13, 0, None, 2)
    simulator = Simulator(fc)
    policy = CausalWindowPolicy(module.model, 0.2)
    policy.reset(scenes, 0)
    for t in range(20, 30):
        policy.observe(simulator.inputs([s.arrays for s in scenes], [t, t]), t)
    plan = policy.plan(simulator.inputs([s.arrays for s in scenes], [30, 30]), 30)
    assert plan.poses.shape == (2, 15, 3) and plan.kinematics.shape == (2, 15, 6)
    dt, xy, kin = 0.2, plan.poses[..., :2], plan.kinematics
    expected = dt * (kin[:, 1:, 0:2] + kin[:, :-1, 0:2]) / 2 - dt**2 / 12 * (kin[:, 1:, 2:4] - kin[:, :-1, 2:4])
    np.testing.assert_allclose(np.diff(xy, axis=1), expected, atol=1e-4)
    yaw = np.unwrap(plan.poses[..., 2], axis=1)
    expected_yaw = dt * (kin[:, 1:, 4] + kin[:, :-1, 4]) / 2 - dt**2 / 12 * (kin[:, 1:, 5] - kin[:, :-1, 5])
    np.testing.assert_allclose(np.diff(yaw, axis=1), expected_yaw, atol=1e-4)
    assert len(policy.cache.window()[1][0]) == module.model.inputs.causal_len  # the causal window's cache


def test_size_sample_cpu_sizes_ccil_and_its_data_is_physvarmixs(tmp_path):
    cfg, datamodule = checks.sample_cpu_config("ccil", tmp_path)
    assert (cfg.model.inputs.causal_len, cfg.model.inputs.causal_interval, cfg.model.causal.num_layers) == (8, 4, 1)
    assert cfg.datamodule.train_aggregation == "per_position"
    assert datamodule.ego_perturbation is None and datamodule.perturb_std == 2.0
    assert datamodule.input_spec.frame == "goal" and datamodule.input_spec.ego_mode == "goal"
    physvarmix, paper = compose_config("train", []).model, compose_config("train", ["experiment=baseline/ccil"]).model
    for key in ("causal_len", "causal_interval", "ego_mode", "perturb_std", "num_agents", "num_lanes"):
        assert paper.inputs[key] == physvarmix.inputs[key], key  # PhysVarMix's data at paper size
    lqr, mpc = cfg.model.lqr, physvarmix.mpc
    for key in ("dt", "pos_w", "yaw_w", "acc_w", "yaw_vel_w", "yaw_acc_w", "control_w", "yaw_rate_reference"):
        assert lqr[key] == mpc[key], key  # the MPC's cost weights


def test_the_bev_renders_a_ccil_checkpoint(ccil_checkpoints, shards, tmp_path):
    checks.check_renders(ccil_checkpoints["lyft"], shards, tmp_path)

"""The UrbanDriver baseline: the re-expression of a frame against a numpy transcription, the differentiable unroll
against the closed-loop simulator driving the same model, gradients through the unroll (and none when detached),
the discounted loss against an independent sum, the encoder's token-order invariance the simulator check relies on,
training a few steps on both samples with its checkpoint evaluated, its configs and Table 1's parameter count."""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import baseline_checks as checks
import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from train_helpers import TINY_BASELINES

from core.config import compose_config
from core.contract import input_spec
from core.errors import InputError
from core.geometry import from_frame
from core.scene import frames_per_future_step
from modules.baselines.unroll import compose, discounts, reexpress, unroll
from modules.baselines.urban_driver import UrbanDriver, UrbanDriverModule
from modules.batch import SCENE_KEYS, random_batch
from pipelines.closed_loop.policies import OneFramePolicy
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.simulator import SimulationConfig, Simulator
from pipelines.features import build_sample
from pipelines.registry import MODELS
from pipelines.training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")
quiet_log = pytest.mark.filterwarnings("ignore:You are trying to `self.log\\(\\)`")  # _step's logging, no Trainer


@pytest.fixture(scope="module")
def ud_checkpoints(cfg_train, tmp_path_factory) -> dict[str, Path]:
    """UrbanDriver's tiny model (a 3-frame unroll) trained 3 steps on each sample: dataset -> last.ckpt."""
    return checks.train_tiny(cfg_train, tmp_path_factory, "urban_driver")


def tiny_module(*overrides: str) -> UrbanDriverModule:
    torch.manual_seed(0)
    return instantiate(compose_config("train", [*TINY_BASELINES["urban_driver"], *overrides]).model, _convert_="all")


# -- the re-expression ------------------------------------------------------------------------------------------


def numpy_view(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points [..., 2] of one frame seen from pose (x, y, yaw) in that frame: R(-yaw) (p - (x, y))."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = points - pose[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def test_reexpress_moves_points_turns_directions_and_keeps_padding_zero():
    rng = np.random.default_rng(3)
    b, a, h, p, q, c, r = 2, 3, 4, 3, 5, 2, 4
    pose = np.array([[1.5, -2.0, 0.7], [-3.0, 0.5, -2.9]])
    agent_xy, agent_yaw, agent_v = rng.normal(0, 10, (b, a, h, 2)), rng.uniform(-3, 3, (b, a, h)), rng.normal(0, 5,
                                                                                                           (b, a, h, 2))
    agents = np.concatenate([agent_xy, np.cos(agent_yaw)[..., None], np.sin(agent_yaw)[..., None], agent_v,
                             rng.integers(1, 4, (b, a, h, 1))], axis=-1)
    seen = np.ones((b, a, h), bool)
    seen[0, 1, :2] = False  # unseen history rows of a visible agent
    seen[1, 2] = False  # a padded agent
    agents[~seen] = 0.0
    lanes = np.concatenate([rng.normal(0, 20, (b, p, q, 6)), rng.integers(0, 2, (b, p, q, 4))], axis=-1)
    lanes_mask = np.array([[True, True, False], [True, False, True]])
    lanes[~lanes_mask] = 0.0
    cross_xy = rng.normal(0, 15, (b, c, r, 2))
    crosswalks = np.concatenate([cross_xy, np.roll(cross_xy, -1, axis=2) - cross_xy, np.ones((b, c, r, 1))], -1)
    cross_mask = np.array([[True, False], [True, True]])
    crosswalks[~cross_mask] = 0.0
    frame = {"ego": np.tile([0, 0, 0, 0, 0, 0, 1.0], (b, 1)), "agents": agents, "agents_mask": seen.any(-1),
             "lanes": lanes, "lanes_mask": lanes_mask, "lanes_point_mask": np.repeat(lanes_mask[..., None], q, -1),
             "crosswalks": crosswalks, "crosswalks_mask": cross_mask,
             "crosswalks_point_mask": np.repeat(cross_mask[..., None], r, -1)}
    torch_frame = {k: torch.from_numpy(np.asarray(v, np.float32) if v.dtype != bool else v) for k, v in frame.items()}
    out = {k: v.double().numpy() for k, v in reexpress(torch_frame, torch.tensor(pose, dtype=torch.float32)).items()}

    for i in range(b):
        turn = np.array([[math.cos(pose[i, 2]), math.sin(pose[i, 2])], [-math.sin(pose[i, 2]), math.cos(pose[i, 2])]])
        ok = seen[i]
        expected = np.concatenate([numpy_view(agent_xy[i], pose[i]), np.cos(agent_yaw[i] - pose[i, 2])[..., None],
                                   np.sin(agent_yaw[i] - pose[i, 2])[..., None], agent_v[i] @ turn.T,
                                   agents[i, ..., 6:]], axis=-1)
        np.testing.assert_allclose(out["agents"][i][ok], expected[ok], atol=1e-4)
        assert (out["agents"][i][~ok] == 0).all()
        points = [numpy_view(lanes[i, ..., k:k + 2], pose[i]) for k in (0, 2, 4)]
        lane = np.concatenate([*points, lanes[i, ..., 6:]], -1)
        np.testing.assert_allclose(out["lanes"][i][lanes_mask[i]], lane[lanes_mask[i]], atol=1e-4)
        assert (out["lanes"][i][~lanes_mask[i]] == 0).all()
        moved = numpy_view(cross_xy[i], pose[i])
        cross = np.concatenate([moved, np.roll(moved, -1, axis=1) - moved, np.ones((c, r, 1))], -1)
        np.testing.assert_allclose(out["crosswalks"][i][cross_mask[i]], cross[cross_mask[i]], atol=1e-4)
        assert (out["crosswalks"][i][~cross_mask[i]] == 0).all()
    for key in ("ego", "agents_mask", "lanes_mask", "lanes_point_mask", "crosswalks_mask", "crosswalks_point_mask"):
        np.testing.assert_array_equal(out[key], frame[key])


# -- the unroll against the closed-loop simulator --------------------------------------------------------------


def test_the_encoder_ignores_the_order_of_agents_lanes_and_crosswalks():
    """The simulator selects the same elements around another origin in another order: the plan must not care."""
    model = tiny_module().model.eval()
    batch = random_batch(model.inputs, 3, torch.Generator().manual_seed(1))
    frame = {key: batch[key][:, -1] for key in SCENE_KEYS}
    shuffled = dict(frame)
    for key, count in (("agents", model.inputs.num_agents), ("lanes", model.inputs.num_lanes),
                       ("crosswalks", model.inputs.num_crosswalks)):
        order = torch.randperm(count, generator=torch.Generator().manual_seed(count))
        for name in (key, f"{key}_mask", f"{key}_point_mask"):
            if name in frame:
                shuffled[name] = frame[name][:, order]
    with torch.no_grad():
        np.testing.assert_allclose(model.plan(shuffled).numpy(), model.plan(frame).numpy(), atol=1e-5)


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_the_unroll_drives_as_the_closed_loop_simulator(shards, dataset):
    """The simulator (log-replay agents, a plan every 0.2 s whose first step is reached exactly) and the unroll of
    the same window agree on every driven pose; radii and caps cover the whole scene, so that both see the same
    elements around origins metres apart."""
    model, steps, start = tiny_module().model.eval(), 5, 20
    scenes = load_scenes(shards / dataset / checks.SPLITS[dataset], 20, 13, start, 2 * steps, 2)
    for scene in scenes:
        arrays = scene.arrays
        inputs = {**asdict(model.inputs), "causal_len": steps, "num_agents": arrays.slot.shape[1],
                  "num_lanes": len(arrays.lanes), "num_crosswalks": max(len(arrays.crosswalks), 1)}
        features = {**compose_config("train", []).features, "agent_radius_m": 1e5, "lane_radius_m": 1e5,
                    "crosswalk_radius_m": 1e5}
        fc = input_spec(features, inputs, frames_per_future_step(features))
        rollout = Simulator(fc, SimulationConfig(replan_every=2)).run([scene], OneFramePolicy(model, 0.2), 0)
        sample = build_sample(arrays, start + 2 * (steps - 1), fc, 0.0, np.random.default_rng(0), per_position=True)
        with torch.no_grad():
            rolled = model.unroll({k: torch.from_numpy(np.asarray(v))[None] for k, v in sample.items()})
        frames = start + 2 * np.arange(steps)
        logged = torch.from_numpy(np.column_stack([arrays.ego_xy[frames], arrays.ego_yaw[frames]]))
        driven = rolled.poses[0].double()
        after = compose(driven[-1:], rolled.trajectories[0, -1, :1].double())  # the last plan's first step
        world = torch.cat([from_frame(driven[:, None], logged)[:, 0], from_frame(after[:, None], logged[-1:])[0]])
        simulated = rollout.sim_pose[0, [*frames, start + 2 * steps]]
        np.testing.assert_allclose(world[:, :2].numpy(), simulated[:, :2], atol=1e-4)
        yaw_error = (world[:, 2].numpy() - simulated[:, 2] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(yaw_error, 0.0, atol=1e-5)
        assert driven[-1, :2].norm() > 1.0  # the untrained model leaves the log: the check is not the log's


# -- gradients and the loss ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("detach", [False, True])
def test_a_later_frames_loss_reaches_the_first_frames_plan_only_through_time(detach):
    model = tiny_module().model.eval()
    batch = random_batch(model.inputs, 2, torch.Generator().manual_seed(2), per_position=True)
    batch["frame_mask"][:] = True
    plans = []

    def policy(frame):
        plans.append(model.plan(frame))
        return plans[-1]

    rolled = unroll(policy, batch, detach)
    loss = (rolled.trajectories[:, 2] - rolled.targets[:, 2]).abs().sum()
    first, own = torch.autograd.grad(loss, [plans[0], plans[2]], allow_unused=True)
    assert own is not None and own.abs().sum() > 0
    if detach:  # connected through the stacking of the plans only: a zero gradient
        assert first is None or (first == 0).all()
    else:
        assert first is not None and first[:, 0].abs().sum() > 0 and (first[:, 1:] == 0).all()  # its first step only


def test_padded_frames_stay_on_the_log_and_the_unroll_starts_at_the_first_valid_frame():
    model = tiny_module().model.eval()
    batch = random_batch(model.inputs, 2, torch.Generator().manual_seed(4), per_position=True)
    batch["frame_mask"][:] = torch.tensor([[False, True, True], [True, True, True]])
    with torch.no_grad():
        rolled = model.unroll(batch)
    assert (rolled.poses[0, :2] == 0).all() and (rolled.poses[1, 0] == 0).all()
    assert rolled.poses[0, 2].abs().sum() > 0 and rolled.poses[1, 1].abs().sum() > 0
    np.testing.assert_allclose(discounts(batch["frame_mask"], 0.8).numpy(), [[0, 1, 0.8], [1, 0.8, 0.64]], atol=1e-7)


@quiet_log
def test_the_loss_is_the_discounted_l1_over_the_unroll_and_bc_perturbs_for_one_frame():
    module = tiny_module()
    model = module.model.eval()
    batch = random_batch(model.inputs, 3, torch.Generator().manual_seed(5), per_position=True)
    with torch.no_grad():
        rolled = model.unroll(batch)
        loss, output = module._step(batch, "val")
    assert output.trajectories.shape == (3, 1, 15, 3)  # validation: the newest logged frame's plan
    scale, mask = model.scale.numpy(), rolled.target_mask.numpy()
    total = weights = 0.0
    for b in range(3):
        first = int(np.argmax(batch["frame_mask"][b].numpy()))
        for u in range(first, 3):
            for t in np.flatnonzero(mask[b, u]):
                error = (rolled.trajectories[b, u, t] - rolled.targets[b, u, t]).numpy()
                error[2] = (error[2] + np.pi) % (2 * np.pi) - np.pi
                total += 0.8 ** (u - first) * (np.abs(error) / scale[t]).sum()
                weights += 0.8 ** (u - first) * 3
    assert float(loss) == pytest.approx(total / weights, rel=1e-5)

    one = tiny_module("model.inputs.causal_len=1").eval()
    batch = random_batch(one.model.inputs, 3, torch.Generator().manual_seed(6), per_position=True)
    with torch.no_grad():
        bc = one.imitation_terms(one.model(batch), batch)["loss"]
        assert float(one._step(batch, "val")[0]) == pytest.approx(float(bc), rel=1e-6)


# -- configs, training and evaluation ---------------------------------------------------------------------------


@pytest.mark.parametrize(("override", "message"), [
    ("model.inputs.frame=goal", "model.inputs.frame must be ego"),
    ("model.inputs.ego_mode=full", "model.inputs.ego_mode must be position"),
    ("model.inputs.frame_targets=false", "model.inputs.frame_targets must be True"),
    ("+model.inputs.ego_perturb.prob=0.5", "the unroll replaces the ego perturbation"),
    ("model.loss.discount=0", "model.loss.discount must be in"),
])
def test_inputs_the_unroll_cannot_drive_are_refused(override, message):
    model = OmegaConf.to_container(compose_config("train", [*TINY_BASELINES["urban_driver"], override]).model)
    with pytest.raises(InputError, match=message):
        UrbanDriverModule(**{key: value for key, value in model.items() if key != "_target_"})


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_urban_driver_trains_and_its_checkpoint_names_its_policy(ud_checkpoints, dataset):
    module = checks.check_trained(ud_checkpoints[dataset], "urban_driver", UrbanDriverModule)
    assert isinstance(module.model, UrbanDriver) and module.model.inputs.causal_len == 3
    metrics = (ud_checkpoints[dataset].parent.parent / "metrics.csv").read_text().splitlines()
    header, last = metrics[0].split(","), metrics[-1].split(",")
    assert float(last[header.index("val/drift_m")]) > 0.0  # the validation unrolled the model off the log
    assert MODELS["urban_driver"].policy is OneFramePolicy


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_urban_driver_evaluates_closed_and_open_loop_by_its_checkpoint(ud_checkpoints, cfg_eval, tmp_path, dataset):
    checks.check_evaluates(ud_checkpoints[dataset], cfg_eval, tmp_path, dataset, "urban_driver")


def test_a_window_not_one_plan_step_apart_is_refused_before_training(cfg_train, tmp_path):
    with pytest.raises(InputError, match="model.inputs.causal_interval must be 2"):
        train(cfg_train(tmp_path, "trainer.max_steps=1", "logger=csv", "model.inputs.causal_interval=3",
                        model=TINY_BASELINES["urban_driver"]))


def test_the_bev_renders_an_urban_driver_checkpoint(ud_checkpoints, shards, tmp_path):
    checks.check_renders(ud_checkpoints["lyft"], shards, tmp_path)


def test_paper_size_has_table_1s_parameter_count(capsys):
    checks.check_paper_size("baseline/urban_driver", 1.8e6, capsys)


def test_size_sample_cpu_sizes_the_baseline(tmp_path):
    cfg, datamodule = checks.sample_cpu_config("urban_driver", tmp_path)
    assert (cfg.model.inputs.causal_len, cfg.model.inputs.causal_interval) == (4, 2)
    assert datamodule.per_position and datamodule.ego_perturbation is None and datamodule.perturb_std == 0.0
    assert datamodule.input_spec.frame == "ego" and datamodule.input_spec.ego_mode == "position"
    paper = compose_config("train", ["experiment=baseline/urban_driver", f"paths.shards_dir={tmp_path}"]).model
    assert paper.inputs.causal_len == 15 and paper.loss.discount == 0.8 and paper.loss.detach_unroll

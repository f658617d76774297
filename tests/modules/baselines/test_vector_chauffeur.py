"""The Vector-Chauffeur baseline end to end: trained a few steps on both samples, its checkpoint evaluated closed
loop and open loop through evaluate() (dispatched by the checkpoint); its data (the ego's past poses, the past
bent towards the perturbed pose, past motion dropout) and its auxiliary losses against independent
transcriptions; the closed loop feeding it the simulated ego's past; its configs and Table 1's parameter count."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import baseline_checks as checks
import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from scene_helpers import frame_of, straight_scene
from train_helpers import TINY_BASELINES

from core.config import compose_config
from core.contract import InputSpec, input_spec
from core.errors import InputError
from core.perturbation import blend_past, offset_pose
from core.scene import frames_per_future_step
from modules.baselines.vector_chauffeur import (
    VectorChauffeur,
    VectorChauffeurModule,
    geometry_loss,
    offroad_distances,
    onroad_loss,
    speed_loss,
)
from pipelines.closed_loop.policies import OneFramePolicy
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.simulator import Simulator
from pipelines.features import _ego_kinematics, build_sample, ego_perturbation
from pipelines.registry import load_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def vc_checkpoints(cfg_train, tmp_path_factory) -> dict[str, Path]:
    """Vector-Chauffeur's tiny model trained 3 steps on each sample: dataset -> last.ckpt."""
    return checks.train_tiny(cfg_train, tmp_path_factory, "vector_chauffeur")


def arc_scene():
    """straight_scene's, the ego on a left arc of radius 40 m at 8 m/s (yaw along it)."""
    scene = straight_scene()
    yaw = 8.0 * scene.timestamp_s / 40.0
    xy = np.column_stack([100.0 + 40.0 * np.sin(yaw), 30.0 + 40.0 * (1 - np.cos(yaw))])
    return replace(scene, ego_xy=xy, ego_yaw=yaw, ego_kinematics=_ego_kinematics(xy, yaw, scene.timestamp_s))


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_vector_chauffeur_trains_and_its_checkpoint_names_its_policy(vc_checkpoints, dataset):
    module = checks.check_trained(vc_checkpoints[dataset], "vector_chauffeur", VectorChauffeurModule)
    assert module.hparams["inputs"]["ego_mode"] == "history" and module.model.scene_encoder.ego_dropout == 0.5
    metrics = (vc_checkpoints[dataset].parent.parent / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"val/imitation", "val/speed", "val/geometry", "val/onroad", "val/loss"} <= set(metrics)


def test_paper_size_has_table_1s_parameter_count(capsys):
    checks.check_paper_size("baseline/vector_chauffeur", 1.5e6, capsys)


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_vector_chauffeur_evaluates_closed_and_open_loop_by_its_checkpoint(vc_checkpoints, cfg_eval, tmp_path,
                                                                           dataset):
    checks.check_evaluates(vc_checkpoints[dataset], cfg_eval, tmp_path, dataset, "vector_chauffeur")


@pytest.mark.parametrize("t", [40, 6])
def test_the_ego_vector_holds_the_past_poses_in_the_ego_frame(t):
    scene = arc_scene()
    cfg = InputSpec(causal_len=1, frame="ego", ego_mode="history", ego_history=6)
    ego = build_sample(scene, t, cfg, 0.0, np.random.default_rng(0))["ego"][-1].reshape(6, 5)
    origin, heading = scene.ego_xy[t], scene.ego_yaw[t]
    for k in range(6):  # newest first, 2 frames (0.2 s) apart
        f = t - 2 * k
        if f < 0:
            np.testing.assert_array_equal(ego[k], 0.0)  # before the scene start
            continue
        yaw = scene.ego_yaw[f] - heading
        want = [*frame_of(scene.ego_xy[f], origin, heading), math.cos(yaw), math.sin(yaw), 1.0]
        np.testing.assert_allclose(ego[k], want, atol=1e-5)
    with pytest.raises(InputError, match="ego_mode history needs model.inputs.ego_history >= 1"):
        InputSpec(ego_mode="history")


def test_the_past_bends_smoothly_towards_the_perturbed_pose():
    scene = arc_scene()
    t, offset = 40, np.array([1.0, -0.8, 0.3])
    xy, yaw = blend_past(scene.ego_xy, scene.ego_yaw, scene.timestamp_s, t, offset, 1.0)
    for f in (t, t - 10, t - 11, 5):  # the perturbed frame itself (the caller's) and 1 s or more before: logged
        np.testing.assert_array_equal(xy[f], scene.ego_xy[f])
        assert yaw[f] == scene.ego_yaw[f]
    for f, share in ((t - 5, 0.5), (t - 2, 0.896), (t - 8, 0.104)):  # 3 s^2 - 2 s^3 at s = 0.5, 0.8, 0.2
        c, s = math.cos(scene.ego_yaw[f]), math.sin(scene.ego_yaw[f])
        lon, lat, turn = share * offset
        want = scene.ego_xy[f] + [c * lon - s * lat, s * lon + c * lat]
        np.testing.assert_allclose(xy[f], want, atol=1e-9)
        assert yaw[f] == pytest.approx(scene.ego_yaw[f] + turn)
    # in a sample: the newest pose is the perturbed one (the frame's origin), the history leads up to it
    cfg = InputSpec(causal_len=1, frame="ego", ego_mode="history", ego_history=6)
    perturbation = ego_perturbation({"ego_perturb": {"prob": 1.0, "past_blend_s": 1.0}})
    for seed in range(5):
        replay = np.random.default_rng(seed)  # build_sample's draws: the origin noise (std 0 here), the offset
        replay.normal(0.0, 0.0, (1, 2))
        drawn = perturbation.draw(replay)
        ego = build_sample(scene, t, cfg, 0.0, np.random.default_rng(seed),
                           ego_perturbation=perturbation)["ego"][-1].reshape(6, 5)
        start = offset_pose(np.array([*scene.ego_xy[t], scene.ego_yaw[t]]), drawn)
        np.testing.assert_allclose(ego[0], [0, 0, 1, 0, 1], atol=1e-5)
        np.testing.assert_allclose(ego[5, :2], frame_of(scene.ego_xy[t - 10], start[:2], start[2]), atol=1e-4)
        moved = offset_pose(np.array([*scene.ego_xy[t - 4], scene.ego_yaw[t - 4]]), 0.648 * drawn)  # s = 0.6
        np.testing.assert_allclose(ego[2, :2], frame_of(moved[:2], start[:2], start[2]), atol=1e-4)


def test_past_motion_dropout_zeroes_the_ego_vector_for_half_the_training_rows():
    module = instantiate(compose_config("train", TINY_BASELINES["vector_chauffeur"]).model, _convert_="all")
    encoder = module.model.scene_encoder
    ego = torch.randn(4000, module.model.inputs.ego_dim)
    encoder.train()
    dropped = (encoder._drop_ego(ego, torch.Generator().manual_seed(0)) == 0).all(dim=-1).float().mean()
    assert 0.46 < dropped < 0.54
    encoder.eval()
    assert torch.equal(encoder._drop_ego(ego, None), ego)


def test_the_auxiliary_losses_against_hand_computed_values():
    start = torch.zeros(1, 2)
    target = torch.tensor([[[2.0, 0.0, 0.0], [4.0, 0.0, 0.0], [6.0, 0.0, 0.0]]])
    trajectory = torch.tensor([[[1.0, 0.5, 0.0], [4.0, 3.0, 0.0], [9.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, True, False]])
    # the target's speeds over its 0.2 s steps: 10, 10 m/s (the third step is masked)
    speeds = torch.tensor([[7.0, 12.5, 30.0]])
    assert speed_loss(speeds, target, mask, start, 0.2).item() == pytest.approx((3.0 + 2.5) / 2, rel=1e-5)
    # the path (0, 0) -> (2, 0) -> (4, 0): waypoints 0.5 and 3 m off it (the third step is masked)
    ones, unit = torch.ones(3), torch.tensor([2.0, 4.0, 6.0])  # metres, or the head's x unit of each step
    assert geometry_loss(trajectory, target, mask, start, ones).item() == pytest.approx((0.5 + 3.0) / 2, rel=1e-5)
    assert geometry_loss(trajectory, target, mask, start, unit).item() == pytest.approx((0.25 + 0.75) / 2, rel=1e-5)
    # one lane along y = 0 from x = 0 to 10, half width 1.75: waypoint 2 is 1.25 m outside, the target never
    centre = torch.stack([torch.linspace(0, 10, 5), torch.zeros(5)], dim=-1)
    lanes = torch.cat([centre, centre + torch.tensor([0.0, 1.75]), centre - torch.tensor([0.0, 1.75]),
                       torch.zeros(5, 4)], dim=-1)[None, None]
    lane_mask, point_mask = torch.ones(1, 1, dtype=torch.bool), torch.ones(1, 1, 5, dtype=torch.bool)
    outside, has_lane = offroad_distances(trajectory[..., :2], lanes, lane_mask, point_mask)
    torch.testing.assert_close(outside, torch.tensor([[0.0, 1.25, 0.0]]), atol=1e-4, rtol=0)
    assert has_lane.all()
    onroad = onroad_loss(trajectory, target, mask, lanes, lane_mask, point_mask, unit)
    assert onroad.item() == pytest.approx(1.25 / 4 / 2, rel=1e-4)
    # no lane at all: no on-road term, and no NaN in the gradient
    trajectory.requires_grad_()
    empty = onroad_loss(trajectory, target, mask, lanes, ~lane_mask, point_mask, ones)
    empty.backward()
    assert empty.item() == 0.0 and torch.isfinite(trajectory.grad).all()


def test_the_model_needs_the_history_ego_input():
    cfg = compose_config("train", [*TINY_BASELINES["vector_chauffeur"], "model.inputs.ego_mode=position",
                                   "model.inputs.ego_dim=7"])
    model = OmegaConf.to_container(cfg.model)
    with pytest.raises(InputError, match="Vector-Chauffeur reads the ego's past poses"):
        VectorChauffeur(model["inputs"], model["transformer"], model["encoder"], model["head"])


def test_the_closed_loop_feeds_the_simulated_egos_past(vc_checkpoints, shards):
    """The history the policy sees at each plan is the simulated ego's (the poses it drove), not the log's."""
    module = load_checkpoint(vc_checkpoints["lyft"])
    features = compose_config("train", []).features
    fc = input_spec(features, dict(module.hparams["inputs"]), frames_per_future_step(features))
    scenes = load_scenes(shards / "lyft" / "train", 20, 13, 20, 12, 2)
    seen = {}

    class Recording(OneFramePolicy):
        def plan(self, inputs, t):
            seen[t] = inputs["ego"].copy()
            return super().plan(inputs, t)

    rollout = Simulator(fc).run(scenes, Recording(module.model, 0.2), 0)
    t = max(seen)
    assert t >= 30
    for b in range(2):
        origin, heading = rollout.sim_pose[b, t, :2], rollout.sim_pose[b, t, 2]
        for k in range(6):
            pose = rollout.sim_pose[b, t - 2 * k]
            want = [*frame_of(pose[:2], origin, heading), math.cos(pose[2] - heading), math.sin(pose[2] - heading)]
            np.testing.assert_allclose(seen[t][b, 0].reshape(6, 5)[k, :4], want, atol=1e-4)
    assert np.abs(rollout.sim_pose[:, t - 4, :2] - rollout.log_pose[:, t - 4, :2]).max() > 1e-3  # not the log


def test_size_sample_cpu_sizes_vector_chauffeur(tmp_path):
    cfg, datamodule = checks.sample_cpu_config("vector_chauffeur", tmp_path)
    assert cfg.model.inputs.causal_len == 1 and cfg.model.encoder.ego_dropout == 0.5
    assert datamodule.ego_perturbation.prob == 0.5 and datamodule.ego_perturbation.past_blend_s == 1.0
    fc = datamodule.input_spec
    assert (fc.frame, fc.ego_mode, fc.ego_history, cfg.model.inputs.ego_dim) == ("ego", "history", 6, 30)


def test_the_bev_renders_a_vector_chauffeur_checkpoint(vc_checkpoints, shards, tmp_path):
    checks.check_renders(vc_checkpoints["lyft"], shards, tmp_path)

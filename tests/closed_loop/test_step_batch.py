"""The closed loop's batched step inputs (``pipelines.features.StepBatch``) give exactly what the per-scene builder
gives: over many scenes and frames, ended scenes, scenes without agents / lanes / crosswalks, padded slots, every ego
mode and frame; and a rollout equals one of the per-scene simulator it replaced, bit for bit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.contract import InputSpec, RasterConfig
from pipelines.closed_loop.policies import (
    CausalWindowPolicy,
    ConstantVelocityPolicy,
    LogReplayPolicy,
)
from pipelines.closed_loop.reactive import ReactiveAgents
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.simulator import KINEMATICS, SimulationConfig, Simulator, _interpolate, agent_boxes
from pipelines.features import build_ego_step, build_step, build_steps
from pipelines.registry import load_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def mixed_scenes(shards):
    """Scenes of both datasets (different frame, track, lane and crosswalk counts: padded slots), one without
    agents, one without lanes and lights, one without crosswalks, one with nothing but its ego."""
    scenes = [s.arrays for s in load_scenes(shards / "lyft" / "train", 20, 13, 0, None)]
    scenes += [s.arrays for s in load_scenes(shards / "nuplan" / "mini", 20, 13, 0, None)]
    assert len({s.num_frames for s in scenes}) > 1 and len({s.slot.shape[1] for s in scenes}) > 1
    first = scenes[0]
    frames, points = first.num_frames, first.lanes.shape[1]
    no_agents = {"slot": np.zeros((frames, 0), np.int32)}
    no_lanes = {"lanes": np.zeros((0, points, 6)), "light_onehot": np.zeros((frames, 0, 4), np.float32),
                "lane_links": np.zeros((0, 3), np.int32)}
    no_crosswalks = {"crosswalks": np.zeros((0, 13, 2))}
    return scenes + [replace(first, **no_agents), replace(first, **no_lanes), replace(scenes[-1], **no_crosswalks),
                     replace(first, **no_agents, **no_lanes, **no_crosswalks)]


def stacked(scenes, frames, cfg, scene_inputs=True):
    build = build_step if scene_inputs else build_ego_step
    steps = [build(s, int(t), cfg) for s, t in zip(scenes, frames, strict=True)]
    return {k: np.stack([step[k] for step in steps]) for k in steps[0]}


def assert_same(expected: dict, got: dict) -> None:
    assert list(got) == list(expected)
    for key, value in expected.items():
        assert got[key].dtype == value.dtype and got[key].shape == value.shape, key
        assert np.array_equal(got[key], value), key


CONFIGS = {"default": InputSpec(), "full": InputSpec(ego_mode="full"),
           "position_ego_frame": InputSpec(ego_mode="position", frame="ego"),
           "history_lane_graph": InputSpec(ego_mode="history", ego_history=4, lane_graph=True),
           "few_slots": InputSpec(num_agents=3, num_lanes=2, num_crosswalks=1, agent_radius_m=200.0)}


@pytest.mark.parametrize("name", CONFIGS)
def test_batched_step_inputs_equal_the_per_scene_builder(mixed_scenes, name):
    cfg = CONFIGS[name]
    rng = np.random.default_rng(0)
    last = np.array([s.num_frames - 1 for s in mixed_scenes])
    draws = [rng.integers(0, last + 1) for _ in range(12)]
    draws += [np.zeros_like(last), last, np.minimum(5, last), np.minimum(last, 3 * last // 4)]  # start, ended
    for frames in draws:
        assert_same(stacked(mixed_scenes, frames, cfg), build_steps(mixed_scenes, frames, cfg))
        assert_same(stacked(mixed_scenes, frames, cfg, False), build_steps(mixed_scenes, frames, cfg, False))


def test_batched_rasters_equal_the_per_scene_builder(mixed_scenes):
    cfg = InputSpec(frame="ego", causal_len=1, causal_interval=1, ego_mode="position",
                        raster=RasterConfig(size_px=48, pixel_m=1.0, history_frames=3))
    frames = np.minimum([s.num_frames - 1 for s in mixed_scenes], 40)
    assert_same(stacked(mixed_scenes, frames, cfg), build_steps(mixed_scenes, frames, cfg))


def reference_run(simulator: Simulator, scenes, policy, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The simulator before the batched step builder: per-scene ``build_step`` inputs and per-scene moves; the
    simulated poses [B, T, 3] and agent boxes [B, T, A, 5]."""
    cfg, frames = simulator.cfg, max(s.end for s in scenes)
    copies = ["ego_xy", "ego_yaw", "ego_kinematics"] + (["agent_xy", "agent_yaw", "agent_velocity"]
                                                         if cfg.reactive_agents else [])
    live = [replace(s.arrays, **{k: getattr(s.arrays, k).copy() for k in copies}) for s in scenes]
    reactive = [ReactiveAgents(a, s.start, cfg.frame_s, cfg.idm) if cfg.reactive_agents else None
                for a, s in zip(live, scenes, strict=True)]
    policy.reset(scenes, seed)
    start, plan, planned_at = min(s.start for s in scenes), None, 0
    for t in range(frames - 1):
        at = [min(t, s.end - 1) for s in scenes]
        inputs = simulator.inputs(live, at, policy.scene_inputs)
        if t < start:
            policy.observe(inputs, t)
            continue
        if (t - start) % cfg.replan_every == 0:
            plan, planned_at = policy.plan(inputs, t), t
        else:
            policy.observe(inputs, t)
        current = np.stack([np.append(a.ego_xy[f], a.ego_yaw[f]) for a, f in zip(live, at, strict=True)])
        kinematics = np.stack([a.ego_kinematics[f, KINEMATICS] for a, f in zip(live, at, strict=True)])
        nxt, nxt_kin = _interpolate(plan, current, kinematics, (t + 1 - planned_at) * cfg.frame_s)
        for b, s in enumerate(scenes):
            if t + 1 >= s.end:
                continue
            a, pose = live[b], nxt[b]
            if reactive[b] is not None:
                simulator._move_agents(reactive[b], a, t)  # noqa: SLF001 - the same agent step
            a.ego_xy[t + 1], a.ego_yaw[t + 1] = pose[:2], pose[2]
            prev = a.ego_kinematics[t]
            yaw = prev[4] + (pose[2] - prev[4] + np.pi) % (2 * np.pi) - np.pi
            if nxt_kin is not None:
                a.ego_kinematics[t + 1] = [*nxt_kin[b][:4], yaw, *nxt_kin[b][4:]]
                continue
            v = (pose[:2] - a.ego_xy[t]) / cfg.frame_s
            rate = (yaw - prev[4]) / cfg.frame_s
            a.ego_kinematics[t + 1] = [v[0], v[1], (v[0] - prev[0]) / cfg.frame_s, (v[1] - prev[1]) / cfg.frame_s,
                                       yaw, rate, (rate - prev[5]) / cfg.frame_s]
    pose = np.zeros((len(scenes), frames, 3))
    for b, a in enumerate(live):
        n = min(frames, a.num_frames)
        pose[b, :n] = np.column_stack([a.ego_xy[:n], a.ego_yaw[:n]])
    return pose, agent_boxes(live, frames)[0]


def eval_scenes(shards, ends=(30, 45, 24, 38, 30, 41, 36, 27)):
    """Scenes of both datasets ending at different frames (the ones that ended wait for the others)."""
    scenes = load_scenes(shards / "lyft" / "train", 20, 13, 3, None) + load_scenes(shards / "nuplan" / "mini", 20,
                                                                                    13, 3, None)
    return [replace(s, end=min(e, s.end)) for s, e in zip(scenes, ends, strict=False)]


@pytest.mark.parametrize("reactive", [False, True])
def test_a_rollout_equals_the_per_scene_simulators(shards, checkpoint, reactive):
    """Model, constant velocity and log replay (reactive agents too): the same simulated poses and agent boxes bit
    for bit (what the scores are computed from)."""
    scenes = eval_scenes(shards)
    simulator = Simulator(InputSpec(), SimulationConfig(reactive_agents=reactive))
    model = load_checkpoint(checkpoint).model
    for policy in (CausalWindowPolicy(model, 0.2), ConstantVelocityPolicy(0.2), LogReplayPolicy(0.1)):
        rollout = simulator.run(scenes, policy, seed=0)
        pose, boxes = reference_run(simulator, scenes, policy, seed=0)
        assert np.array_equal(rollout.sim_pose, pose) and np.array_equal(rollout.agent_boxes, boxes)
        moved = np.abs(rollout.sim_pose - rollout.log_pose)[rollout.simulated].max()
        assert moved > 1e-3 or isinstance(policy, LogReplayPolicy)


def test_the_policy_sees_the_per_scene_inputs_of_the_live_state(shards):
    """Every frame, including the ended scenes', the inputs a policy gets are ``build_step``'s of the simulated
    state."""
    scenes = eval_scenes(shards)
    cfg = InputSpec()
    checked = []

    class Recording(Simulator):
        def _live(self, scenes):
            self.live, ego = super()._live(scenes)
            return self.live, ego

    simulator = Recording(cfg)

    class Checking(ConstantVelocityPolicy):
        scene_inputs = True

        def plan(self, inputs, t):
            at = [min(t, s.end - 1) for s in scenes]
            assert_same(stacked(simulator.live, at, cfg), inputs)
            checked.append(t)
            return super().plan(inputs, t)

    simulator.run(scenes, Checking(0.2), seed=0)
    assert len(checked) == max(s.end for s in scenes) - 1 - min(s.start for s in scenes)

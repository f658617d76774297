"""The load-time feature builder on hand-made scenes, against direct computations of the frame transform."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scene_helpers import F, frame_of, straight_scene

from core.contract import InputSpec
from pipelines.features import GOAL_LOOKAHEAD_M, build_sample, build_step


@pytest.fixture
def scene():
    return straight_scene()


def test_agents_in_the_goal_frame(scene):
    cfg = InputSpec()
    out = build_sample(scene, 40, cfg, 0.0, np.random.default_rng(0))
    origin = scene.ego_xy[40]
    heading = np.arctan2(30.0 - origin[1], 400.0 - origin[0])  # towards the goal: 0 here
    newest = out["agents"][-1]
    assert out["agents_mask"][-1].sum() == 1  # agent 9 is 700 m away
    np.testing.assert_allclose(newest[0, -1, :2], frame_of([120.0, 33.0], origin, heading), atol=1e-5)
    np.testing.assert_allclose(newest[0, -1, 2:4], [np.cos(0.5 - heading), np.sin(0.5 - heading)], atol=1e-6)
    assert newest[0, -1, 6] == 2.0  # category 1 (+1, so that 0 means padding)
    # history: 12 frames, the oldest first, all present
    assert (newest[0, :, 6] == 2.0).all()


def test_window_is_masked_before_the_scene_start(scene):
    out = build_sample(scene, 6, InputSpec(), 0.0, np.random.default_rng(0))
    expected = (6 - 2 * np.arange(14, -1, -1)) >= 0
    np.testing.assert_array_equal(out["frame_mask"], expected)
    assert not out["agents_mask"][~expected].any() and not out["lanes_mask"][~expected].any()


def test_target_and_its_mask(scene):
    cfg = InputSpec()
    out = build_sample(scene, 40, cfg, 0.0, np.random.default_rng(0))
    future = 40 + 2 * np.arange(1, 16)
    ok = future < F
    np.testing.assert_array_equal(out["target_mask"], ok)
    expected = frame_of(scene.ego_xy[future[ok]], scene.ego_xy[40], 0.0)
    np.testing.assert_allclose(out["target"][ok, :2], expected, atol=1e-4)
    assert (out["target"][~ok] == 0).all()


def test_ego_state_is_in_the_body_frame():
    scene = straight_scene(speed=5.0, goal=(100.0, 400.0))  # goal to the north: frame rotated by ~90 deg
    out = build_sample(scene, 30, InputSpec(), 0.0, np.random.default_rng(0))
    x, y, psi, vx, vy = out["ego_state0"][:5]
    # the frame points at the goal moved GOAL_LOOKAHEAD_M on along the final heading (east here)
    heading = np.arctan2(400.0 - 30.0, 100.0 + GOAL_LOOKAHEAD_M - scene.ego_xy[30, 0])
    assert abs(x) < 1e-4 and abs(y) < 1e-4
    assert psi == pytest.approx(-heading, abs=1e-5)
    assert vx == pytest.approx(5.0, abs=1e-4) and vy == pytest.approx(0.0, abs=1e-4)


def test_perturbation_moves_the_origin_with_the_configured_std(scene):
    rng = np.random.default_rng(1)
    xs = np.array([build_sample(scene, 40, InputSpec(), 2.0, rng)["ego"][-1, 0] for _ in range(400)])
    ego = build_sample(scene, 40, InputSpec(ego_mode="full"), 0.0, rng)["ego"][-1]
    assert ego[0] == 0.0 and ego[4] == pytest.approx(5.0, abs=1e-4)
    xs_full = np.array([build_sample(scene, 40, InputSpec(ego_mode="full"), 2.0, rng)["ego"][-1, 0]
                        for _ in range(400)])
    assert 1.7 < xs_full.std() < 2.3  # the ego seen from a perturbed origin
    assert xs.std() > 1.0  # goal mode: the goal seen from a perturbed origin
    position = build_sample(scene, 40, InputSpec(ego_mode="position"), 0.0, rng)["ego"][-1]
    np.testing.assert_array_equal(position, [0, 0, 0, 0, 0, 0, 1])
    with pytest.raises(ValueError, match="ego_mode"):
        build_sample(scene, 40, InputSpec(ego_mode="bogus"), 0.0, rng)


def test_lane_lights_and_radius(scene):
    out = build_sample(scene, 40, InputSpec(), 0.0, np.random.default_rng(0))
    window = 40 - 2 * np.arange(14, -1, -1)
    lights = out["lanes"][:, 0, 0, 6:10]
    for k, frame in enumerate(window):
        expected = [0, 0, 1, 0] if frame == 10 else [0, 0, 0, 1]  # red at frame 10, unknown otherwise
        np.testing.assert_array_equal(lights[k], expected)
    # distance = to the nearest of the 20 lane points (5.3 m apart): the ego on the lane is within 2.7 m
    near = build_sample(scene, 40, InputSpec(lane_radius_m=2.7), 0.0, np.random.default_rng(0))
    assert near["lanes_mask"].sum() == 15
    none = build_sample(scene, 40, InputSpec(lane_radius_m=0.01), 0.0, np.random.default_rng(0))
    assert none["lanes_mask"].sum() < 15
    assert out["crosswalks_mask"].sum() == 0


def test_per_position_targets_are_each_frames_own_future(scene):
    """Frame i of the window gets the target a window ending at its own frame would have (no perturbation)."""
    cfg = InputSpec(causal_len=5, causal_interval=2)
    t = 6  # window frames -2, 0, 2, 4, 6: the first is before the scene start
    sample = build_sample(scene, t, cfg, 0.0, np.random.default_rng(0), per_position=True)
    assert sample["frame_target"].shape == (5, cfg.future_steps, 3) and sample["frame_ego_state0"].shape == (5, 9)
    np.testing.assert_array_equal(sample["frame_target"][-1], sample["target"])
    for i, frame in enumerate((0, 2, 4, 6), start=1):
        own = build_sample(scene, frame, cfg, 0.0, np.random.default_rng(0))
        np.testing.assert_allclose(sample["frame_target"][i], own["target"], atol=1e-6)
        np.testing.assert_array_equal(sample["frame_target_mask"][i], own["target_mask"])
        np.testing.assert_allclose(sample["frame_ego_state0"][i], own["ego_state0"], atol=1e-6)
    assert not sample["frame_target_mask"][0].any() and not sample["frame_target"][0].any()


def test_the_frame_points_along_the_road_where_a_scene_ends_stopped_on_its_goal():
    # Stopped from frame 50 on, exactly on the stored goal, heading north-east: without the lookahead the
    # direction to the goal is 0 / 0 (atan2 gives 0, east) and flips once passed.
    t = np.arange(F) * 0.1
    s = np.minimum(t, 5.0) * 4.0
    yaw = np.pi / 4
    ego_xy = np.column_stack([s * np.cos(yaw), s * np.sin(yaw)])
    base = straight_scene()
    scene = replace(base, ego_xy=ego_xy, ego_yaw=np.full(F, yaw),
                    goal=ego_xy[-1] + GOAL_LOOKAHEAD_M * np.array([np.cos(yaw), np.sin(yaw)]))
    out = build_step(scene, F - 1, InputSpec())
    assert float(out["heading"]) == pytest.approx(yaw, abs=1e-9)
    rebuilt = straight_scene(goal=(400.0, 30.0))
    np.testing.assert_allclose(rebuilt.goal, [400.0 + GOAL_LOOKAHEAD_M, 30.0])  # index_scene moves the goal on

"""Reactive (IDM) agents on hand-made scenes: IDM against its formula, an agent whose logged path runs through
the parked ego stops behind it (log replay collides), a free agent keeps to its log and never gets ahead of it."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core.contract import InputSpec
from core.scene import Category
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.policies import LogReplayPolicy
from pipelines.closed_loop.reactive import IDMConfig, idm_acceleration
from pipelines.closed_loop.scenes import EvalScene
from pipelines.closed_loop.scoring import RolloutScorer
from pipelines.closed_loop.simulator import SimulationConfig, Simulator
from pipelines.features import index_scene

F = 120  # 12 s at 10 Hz
FOOTPRINT = EgoFootprint(4.87, 1.85)


def scene_with_agent(agent_x: np.ndarray, ego_x: float = 60.0) -> EvalScene:
    """The ego parked at (ego_x, 0); one 4.5 x 1.9 vehicle whose logged centre moves along y = 0 (agent_x per
    frame); a parked car far away."""
    t = np.arange(F) * 0.1
    frames = np.concatenate([np.arange(F), np.arange(F)])
    tracks = np.concatenate([np.full(F, 3), np.full(F, 8)])
    xy = np.concatenate([np.column_stack([agent_x, np.zeros(F)]), np.tile([0.0, 80.0], (F, 1))])
    vx = np.gradient(agent_x, t)
    velocity = np.concatenate([np.column_stack([vx, np.zeros(F)]), np.zeros((F, 2))]).astype(np.float32)
    order = np.argsort(frames, kind="stable")
    lane = np.column_stack([np.linspace(-50, 150, 20), np.zeros(20)])
    arrays = index_scene(
        ego_xy=np.tile([ego_x, 0.0], (F, 1)), ego_yaw=np.zeros(F), timestamp_ns=(t * 1e9).astype(np.int64),
        goal=(200.0, 0.0), agent_frame=frames[order], agent_track=tracks[order], agent_xy=xy[order],
        agent_yaw=np.zeros(2 * F, np.float32), agent_velocity=velocity[order],
        agent_category=np.full(2 * F, Category.VEHICLE, np.int8), agent_extent=np.tile([4.5, 1.9], (2 * F, 1)),
        light_frame=np.zeros(0, np.int32), light_lane_index=np.zeros(0, np.int64), light_state=np.zeros(0, np.int8),
        lane_geometry=np.concatenate([lane, lane + [0, 1.75], lane - [0, 1.75]], axis=1)[None],
        lane_has_light=np.array([False]), crosswalks=np.zeros((0, 13, 2)), margin_m=80.0)
    return EvalScene("hand/0", "none", arrays, 0, F)


def simulate(scene: EvalScene, reactive: bool):
    cfg = SimulationConfig(reactive_agents=reactive, footprint=FOOTPRINT)
    return Simulator(InputSpec(), cfg).run([scene], LogReplayPolicy(0.1), seed=0)


def test_idm_matches_its_formula():
    cfg = IDMConfig()
    v, v0, gap, dv = np.array([8.0]), np.array([12.0]), np.array([20.0]), np.array([3.0])
    desired = 1.0 + 8.0 * 1.5 + 8.0 * 3.0 / (2 * np.sqrt(1.0 * 2.0))
    expected = 1.0 * (1 - (8.0 / 12.0) ** 4 - (desired / 20.0) ** 2)
    assert idm_acceleration(v, v0, gap, dv, cfg) == pytest.approx(expected)
    assert idm_acceleration(np.array([12.0]), v0, np.array([np.inf]), np.array([0.0]), cfg) == pytest.approx(0.0)


def test_an_agent_whose_path_runs_through_the_ego_stops_behind_it():
    scene = scene_with_agent(np.arange(F) * 1.0)  # 10 m/s from x = 0, through the ego at x = 60
    scorer = RolloutScorer(FOOTPRINT, 0.1, "lateral")
    assert scorer.update(simulate(scene, reactive=False))["collision"][0] == 1.0  # log replay drives into it
    rollout = simulate(scene, reactive=True)
    assert RolloutScorer(FOOTPRINT, 0.1, "lateral").update(rollout)["collision"][0] == 0.0
    agent = rollout.agent_boxes[0, :, np.flatnonzero(scene.arrays.slot[0] >= 0)[0]]  # track 3's column
    x = agent[:, 0]
    assert np.all(np.diff(x) >= -1e-9) and np.all(x <= np.arange(F) * 1.0 + 1e-9)  # never ahead of the log
    ego = shapely.box(60 - 4.87 / 2, -1.85 / 2, 60 + 4.87 / 2, 1.85 / 2)
    final = shapely.box(x[-1] - 2.25, -0.95, x[-1] + 2.25, 0.95)
    assert 0.9 <= ego.distance(final) <= 3.0  # stopped about the IDM minimum gap behind the ego
    assert abs(x[-1] - x[-10]) < 0.2  # nearly at rest: IDM closes the last centimetres to its gap slowly


def test_a_free_agent_keeps_to_its_log_and_waits_where_the_log_waits():
    logged = np.concatenate([np.arange(50) * 0.8, np.full(30, 39.2), 39.2 + np.arange(1, 41) * 0.8])
    scene = scene_with_agent(logged, ego_x=-40.0)  # the ego is behind it, out of its way
    rollout = simulate(scene, reactive=True)
    x = rollout.agent_boxes[0, :, np.flatnonzero(scene.arrays.slot[0] >= 0)[0], 0]
    assert np.all(x <= logged + 1e-9)
    np.testing.assert_allclose(x[:50], logged[:50], atol=1e-6)  # cruising at its logged speed = its v0
    np.testing.assert_allclose(x[50:80], 39.2, atol=1e-6)  # waits where the log waits (a red light, say)
    # then pulls away at IDM's accel_max of 1 m/s^2 (about 0.5 a t^2 = 8 m in 4 s), behind the log's jump start
    assert 6.0 < x[-1] - 39.2 < 8.1

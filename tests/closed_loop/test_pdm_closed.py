"""PDM-Closed (pipelines/closed_loop/pdm_closed.py, pdm_scorer.py): the proposal set, the scorer's aggregate against a
transcription of ``PDMScorer._aggregate_scores``, a stopped car ahead with a free left lane, and ``policy=pdm_closed``
on the nuPlan sample. The hand-built roads are test_idm_planner.py's."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from core.contract import InputSpec
from modules.metrics.nuplan.trace import box_polygons, boxes_collide
from pipelines.closed_loop import pdm_closed
from pipelines.closed_loop.pdm_closed import PDMClosedPolicy
from pipelines.closed_loop.pdm_scorer import _collide, aggregate
from pipelines.closed_loop.runner import make_policy
from pipelines.closed_loop.scenes import EvalScene
from pipelines.closed_loop.simulator import SimulationConfig, Simulator
from pipelines.closed_loop.tracker import BicycleConfig, LQRConfig
from pipelines.evaluation import evaluate
from tests.closed_loop.test_idm_planner import PACIFICA, road_map, scene_arrays, straight_log, straight_road

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_proposals_are_three_paths_times_five_speeds():
    """Centreline, then -1 m and +1 m (left positive) parallels, each with targets 0.2 .. 1.0 x the 12 m/s limit."""
    road = straight_road(12.0)
    arrays = scene_arrays(road, straight_log(0.0, 5.0, 3.0))
    policy = PDMClosedPolicy({"road": road}, PACIFICA)
    policy.reset([EvalScene("log/scene", "road", arrays, 0, arrays.num_frames)], 0)
    ys = [np.unique(np.round(p.xy[:, 1], 9)) for p in policy.paths[0]]
    assert [y.tolist() for y in ys] == [[0.0], [-1.0], [1.0]]
    assert np.array(policy.cfg.speed_limit_fractions) * 12.0 == pytest.approx([2.4, 4.8, 7.2, 9.6, 12.0])


@pytest.mark.parametrize("raw", [[10.0, 5.0, 20.0], [0.05, 0.0, 0.02]])
def test_the_aggregate_is_the_sources_weighted_formula(raw):
    multi = np.array([[1.0, 0.5, 1.0], [1.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    ttc, comfort = np.array([1.0, 0.0, 1.0]), np.array([0.0, 1.0, 1.0])
    product = multi.prod(0)
    progress = np.array(raw) * product
    norm = progress / progress.max() if progress.max() > 0.1 else np.where(product == 0, 0.0, 1.0)
    expected = product * (5 * norm + 5 * ttc + 2 * comfort) / 12
    total, got = aggregate(multi, np.array(raw), ttc, comfort)
    assert got == pytest.approx(norm) and total == pytest.approx(expected)


def two_lane_road():
    """lane_a along y = 0 and lane_l along y = 4 (x -50 .. 1000), both roadblock 1."""
    return road_map({"lane_a": ([(-50, 0), (1000, 0)], "1", 12.0), "lane_l": ([(-50, 4), (1000, 4)], "1", 12.0)},
                    [])


def drive_recorded(monkeypatch, arrays, road) -> tuple[np.ndarray, list, list]:
    """PDM-Closed driving the scene (the perfect controller: under ``lqr`` our plans start at the ego, so the
    tracker sees no lateral error to an offset path; see the module docstring of pdm_closed.py): the rear-axle
    poses [F, 3], and each plan's inputs and Plan and its scene's proposal ``Scores``, recorded."""
    policy = PDMClosedPolicy({"road": road}, PACIFICA)
    plans, scores = [], []
    plan, score = policy.plan, pdm_closed.score_proposals
    monkeypatch.setattr(policy, "plan", lambda inputs, t: plans.append((inputs, plan(inputs, t))) or plans[-1][1])
    monkeypatch.setattr(pdm_closed, "score_proposals", lambda *a: scores.append(score(*a)) or scores[-1])
    rollout = Simulator(InputSpec(), SimulationConfig(footprint=PACIFICA)).run(
        [EvalScene("log/scene", "road", arrays, 0, arrays.num_frames)], policy, seed=0)
    return rollout.sim_pose[0], plans, scores


def test_every_proposal_colliding_within_2_s_brakes(monkeypatch):
    """A car stopped 1 m ahead of the ego's front at 3 m/s: IDM's 3 m/s^2 cannot stop short of it, so all 15
    proposals hit it at fault (a stopped track) within 2 s, and at <= 5 m/s the plan is ``PDMEmergencyBrake``'s:
    poses along the heading at 1.1 (v + clip(-10 v, -4.05, 2.4)) m/s (here backwards), not the best proposal."""
    road = two_lane_road()
    car_x = PACIFICA.centre_offset + PACIFICA.length / 2 + 1.0 + 4.5 / 2
    arrays = scene_arrays(road, straight_log(0.0, 3.0, 3.0), route=("1",), parked=[(car_x, 0.0)])
    _, plans, scores = drive_recorded(monkeypatch, arrays, road)
    first = scores[0]
    assert len(first.total) == 15 and np.all(first.no_collision == 0.0) and np.all(first.collision_index <= 20)
    inputs, plan = plans[0]
    v = float(inputs["ego_state0"][0, 3])
    assert 0.2 < v <= 5.0
    correcting = 1.1 * (v + np.clip(-10.0 * v, -4.05, 2.40))
    assert plan.poses[0, :, 0] == pytest.approx(correcting * plan.times, abs=1e-6)
    assert plan.poses[0, :, 1:] == pytest.approx(np.zeros((len(plan.times), 2)), abs=1e-6)


def test_a_stopped_car_in_the_ego_lane_is_passed_on_the_free_side(monkeypatch):
    """A car stopped 16 m ahead, 1.6 m right of the ego lane's centre (lane_l, left, free): the centreline and
    the -1 m (right) paths overlap it and IDM's 3 m/s^2 from 8 m/s cannot stop short of it, so their 10
    proposals score 0 (at-fault collision with a stopped track); the +1 m paths clear it (1 + 1.6 > (2.297 +
    1.8) / 2), and the best is the fastest of them, index 14 (the most progress; path-major), by the scorer's
    rule. The simulated ego never overlaps the car."""
    road = two_lane_road()
    arrays = scene_arrays(road, straight_log(0.0, 8.0, 8.0), route=("1",), parked=[(16.0, -1.6)])
    pose, plans, scores = drive_recorded(monkeypatch, arrays, road)
    first = scores[0]
    assert np.all(first.no_collision[:10] == 0.0) and np.all(first.total[:10] == 0.0)
    assert np.all(first.no_collision[10:] == 1.0) and int(np.argmax(first.total)) == 14
    assert first.progress[14] == pytest.approx(1.0)
    centre = pose[:, :2] + PACIFICA.centre_offset * np.column_stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])])
    ego = box_polygons(np.column_stack([centre, pose[:, 2], np.full((len(pose), 2), [PACIFICA.length,
                                                                                       PACIFICA.width])]))
    car = box_polygons(np.array([16.0, -1.6, 0.0, 4.5, 1.8]))
    assert not np.any(shapely.intersects(ego, car))


def test_make_policy_simulates_the_proposals_with_the_simulations_controller():
    """The tracker and bicycle PDM-Closed simulates its proposals with are the simulation config's (Lyft's poses
    are the box centre: the rear axle lies ``rear_axle_offset`` behind them), not the devkit's defaults."""
    lqr, bicycle = LQRConfig(q_longitudinal=3.0, tracking_horizon=7), BicycleConfig(wheelbase=2.8, rear_axle_offset=1.3)
    policy = make_policy("pdm_closed", None, None, 0.1, 0.1, {}, SimulationConfig(footprint=PACIFICA, lqr=lqr,
                                                                                   bicycle=bicycle))
    assert policy.tracker.cfg == lqr and policy.tracker.bicycle.cfg == bicycle and policy.rear == 1.3
    assert policy.to_centre == pytest.approx(1.3 + PACIFICA.centre_offset)


def test_policy_pdm_closed_evaluates_the_nuplan_sample(cfg_eval, tmp_path):
    out = evaluate(cfg_eval(tmp_path, "nuplan", "policy=pdm_closed", "num_scenes=2", "simulation.horizon_s=2.0"))
    report = json.loads((out / "report.json").read_text())
    assert report["policy"] == "pdm_closed" and 0.0 <= report["cls_nr"] <= 1.0
    assert (out / "report.md").is_file()


def test_the_scorers_collision_test_is_boxes_collide():
    """``_collide`` skips far pairs and the ones a box side separates, so it must equal ``boxes_collide`` (masked by
    the candidates) exactly, touching boxes (shapely: intersecting) included."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        n, t, k = 15, 6, int(rng.integers(0, 12))
        base = np.array([6e5, 4e6])
        ego = np.concatenate([base + 3 * rng.normal(size=(n, t, 1, 2)), rng.uniform(-3, 3, (n, t, 1, 1)),
                              np.broadcast_to([5.176, 2.297], (n, t, 1, 2))], -1)
        objects = np.concatenate([base + 8 * rng.normal(size=(1, t, k, 2)), rng.uniform(-3, 3, (1, t, k, 1)),
                                  rng.uniform(0.3, 6, (1, t, k, 2))], -1)
        if k:  # alongside the first proposal's box, sides touching
            x, y, yaw = ego[0, 0, 0, :3]
            side = (2.297 + objects[0, 0, 0, 4]) / 2
            objects[0, 0, 0, :3] = [x - side * np.sin(yaw), y + side * np.cos(yaw), yaw]
        candidate = rng.uniform(size=(n, t, k)) > 0.2
        assert np.array_equal(_collide(ego, objects, candidate), boxes_collide(ego, objects) & candidate)

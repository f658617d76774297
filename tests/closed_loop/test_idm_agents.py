"""nuPlan's CLS-R agents (pipelines/closed_loop/idm_agents.py): hand-built roads (test_idm_planner's) whose outcomes
follow from the devkit's rules (forward-Euler IDM on a free lane, a stopped car ahead, a red connector, the fork's
lowest-curvature edge, the snap's overlap check, the 100 m range), and ``reactive_model=lane_graph`` on the small
nuPlan sample: agents move, the report names the score cls_r."""

from __future__ import annotations

import json
import logging
import math
from dataclasses import replace

import numpy as np
import pytest
import shapely
from test_idm_planner import PACIFICA, road_map, scene_arrays, straight_log, straight_road

from core.contract import InputSpec
from core.errors import InputError
from pipelines.closed_loop.idm_agents import IDMAgents, IDMAgentsConfig, curvature_at_start
from pipelines.closed_loop.lane_map import GREEN, LaneMap
from pipelines.closed_loop.policies import LogReplayPolicy
from pipelines.closed_loop.scenes import EvalScene, load_scenes
from pipelines.closed_loop.simulator import SimulationConfig, Simulator
from pipelines.evaluation import evaluate
from pipelines.preprocess.shard_reader import load_maps

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CFG = IDMAgentsConfig()
DT = 0.1
HALF_LENGTH = 4.5 / 2  # scene_arrays' vehicles are 4.5 x 1.8


def free_road(speed_limit: float = 12.0):
    """test_idm_planner's straight road (lane_a x -50 .. 150, connector_ab .. 160, lane_b .. 1000) without a light."""
    return road_map({"lane_a": ([(-50, 0), (150, 0)], "1", speed_limit),
                     "connector_ab": ([(150, 0), (160, 0)], "2", speed_limit),
                     "lane_b": ([(160, 0), (1000, 0)], "3", speed_limit)},
                    [("lane_a", "connector_ab"), ("connector_ab", "lane_b")])


def ego_box(x: float, y: float = 30.0) -> np.ndarray:
    """The ego's footprint heading +x; by default beside the road (y = 30), on nothing's path."""
    return np.array([x, y, 0.0, PACIFICA.length, PACIFICA.width])


def build(road, cars: list[tuple[float, float, float]], frames: int, ego=None, red=None):
    """The agents of a scene with vehicles at (x, y, logged speed along +x) in every frame (the logged ego, whose
    surroundings give the scene its lanes and lights, parked at the first), the ego's box ``ego``
    (default beside the first car), and the scene with their rows."""
    arrays = scene_arrays(road, straight_log(cars[0][0], 0.0, (frames - 1) * DT), parked=[c[:2] for c in cars],
                          red=red)
    for k, (_, _, speed) in enumerate(cars):
        arrays.agent_velocity[arrays.slot[:, k]] = [speed, 0.0]
    lane_map = LaneMap.build(road, "road")
    ids = lane_map.scene_lane_ids(EvalScene("log/scene", "road", arrays, 0, frames))
    box = ego_box(cars[0][0]) if ego is None else ego
    agents = IDMAgents(arrays, lane_map, ids, 0, frames, DT, box, 0.0)
    return agents, agents.with_rows(arrays), ids


def drive(agents, scene, steps: int, ego=None) -> tuple[np.ndarray, np.ndarray]:
    """Step the agents ``steps`` frames (the ego at ``ego`` or beside the first agent): x [steps + 1, K] and speed
    [steps + 1, K] of every agent's track, read back from the scene's rows (NaN where it has none)."""
    x = np.full((steps + 1, scene.slot.shape[1]), np.nan)
    speed = np.full_like(x, np.nan)
    for t in range(steps + 1):
        rows = scene.slot[t]
        x[t, rows >= 0] = scene.agent_xy[rows[rows >= 0], 0]
        speed[t, rows >= 0] = np.linalg.norm(scene.agent_velocity[rows[rows >= 0]], axis=1)
        if t < steps:
            box = ego if ego is not None else ego_box(agents.agents[0].pose()[0])
            agents.step(scene, t, box, 0.0)
    return x, speed


def test_on_a_free_lane_an_agent_accelerates_toward_the_speed_limit():
    """From 5 m/s at x = 0 on lane_a (its path ends at x = 150; 100 m left, more than 20 + 12 x 1.5, so no edge is
    added in the first second): the devkit's free road, a leader at the path's end less half the car's length at 0
    m/s, one forward-Euler step per frame. Then, the path extended, the speed approaches the 12 m/s limit."""
    agents, scene, _ = build(free_road(), [(0.0, 0.0, 5.0)], 301)
    x, speed = drive(agents, scene, 300)
    px, v = 0.0, 5.0
    for n in range(10):
        gap = (150.0 - px) - HALF_LENGTH
        s_star = 1.0 + 1.5 * v + v * v / (2 * math.sqrt(1.0 * 2.0))
        accel = 1.0 * (1 - (v / 12.0) ** 4 - (s_star / max(gap, 1.0)) ** 2)
        px, v = px + DT * v, max(v + DT * min(max(accel, -2.0), 1.0), 0.0)
        assert x[n + 1, 0] == pytest.approx(px, abs=1e-9) and speed[n + 1, 0] == pytest.approx(v, abs=1e-9)
    assert agents.agents[0].route[-1] == "lane_b"
    assert 12.0 - 0.3 < speed[-1, 0] <= 12.0 + 1e-9 and np.nanmax(speed) <= 12.0 + 1e-9


def test_an_agent_behind_a_stopped_car_stops_about_the_min_gap_behind_it():
    """The ego stopped on the lane at x = 60 (its rear at 60 - length / 2): the agent from 8 m/s brakes and comes
    to rest with its front bumper within min_gap_to_lead_agent of the ego's rear (IDM's standstill gap s0; the
    devkit measures it from the projected footprint, which at rest is the box), never touching it."""
    stopped = ego_box(60.0, 0.0)
    agents, scene, _ = build(free_road(), [(0.0, 0.0, 8.0)], 301, ego=stopped)
    x, speed = drive(agents, scene, 300, ego=stopped)
    gap = (60.0 - PACIFICA.length / 2) - (x[:, 0] + HALF_LENGTH)
    assert gap.min() > 0.0 and speed[-20:, 0].max() < 0.01
    assert CFG.min_gap_to_lead_agent - 0.5 < gap[-1] <= CFG.min_gap_to_lead_agent + 0.05


def test_an_agent_stops_at_a_red_connector_and_goes_on_green():
    """connector_ab (x 150 .. 160) has a light. Red: plan_route adds no lit edge unless green, so the path ends at
    x = 150 and the agent stops with its front about min gap before it. Green from 20 s: the route takes the
    connector and lane_b and the agent drives on."""
    road = straight_road()
    agents, scene, ids = build(road, [(100.0, 0.0, 8.0)], 401, red="connector_ab")
    scene.light_onehot[200:, list(ids).index("connector_ab")] = np.eye(4)[GREEN]
    x, speed = drive(agents, scene, 400)
    front = x[:, 0] + HALF_LENGTH
    assert front[:200].max() < 150.0 and speed[190:200, 0].max() < 0.01
    assert 150.0 - front[199] == pytest.approx(CFG.min_gap_to_lead_agent, abs=0.3)
    assert front[-1] > 175.0 and "connector_ab" in agents.agents[0].route


def test_a_connector_turning_red_on_the_route_stops_the_agent_at_its_stop_line():
    """Green at the first step: the agent 25 m before the connector adds it to its route. Red from then on: the
    connector's stop line (its first metre) is an obstacle at 0 m/s on the path and the agent comes to rest about
    min gap before x = 150, though its path goes on."""
    road = straight_road()
    agents, scene, ids = build(road, [(125.0, 0.0, 3.0)], 201, red="connector_ab")
    scene.light_onehot[1, list(ids).index("connector_ab")] = np.eye(4)[GREEN]
    x, speed = drive(agents, scene, 200)
    assert list(agents.agents[0].route) == ["lane_a", "connector_ab", "lane_b"]
    front = x[:, 0] + HALF_LENGTH
    assert front.max() < 150.0 and speed[-10:, 0].max() < 0.05
    assert 150.0 - front[-1] == pytest.approx(CFG.min_gap_to_lead_agent, abs=0.3)


def circle(radius: float, turn: float) -> list[tuple[float, float]]:
    """A left turn of ``turn`` rad on a circle of ``radius`` from the origin heading +x."""
    return [(radius * math.sin(a), radius - radius * math.cos(a)) for a in np.linspace(0.0, turn, 40)]


def fork():
    """lane_a (x -50 .. 50) forks into connector_l, a left turn of radius 20 m (listed first), and connector_s,
    straight on."""
    turn = [(50 + x, y) for x, y in circle(20.0, 0.6)]
    return road_map({"lane_a": ([(-50, 0), (50, 0)], "1", 10.0),
                     "connector_l": (turn, "2", 10.0),
                     "connector_s": ([(50, 0), (70, 0)], "3", 10.0),
                     "lane_l": ([turn[-1], (200, 100)], "4", 10.0),
                     "lane_s": ([(70, 0), (300, 0)], "5", 10.0)},
                    [("lane_a", "connector_l"), ("lane_a", "connector_s"), ("connector_l", "lane_l"),
                     ("connector_s", "lane_s")])


def test_at_a_fork_an_agent_takes_the_lowest_curvature_edge():
    """plan_route's choice among outgoing edges: the lowest |curvature| at the edge's start (3 points 2 m apart):
    the straight connector, though the curving one is listed first. The estimate itself: 1 / r on a circle."""
    agents, scene, _ = build(fork(), [(20.0, 0.0, 8.0)], 101)
    x, _ = drive(agents, scene, 100)
    assert list(agents.agents[0].route) == ["lane_a", "connector_s", "lane_s"]
    assert x[-1, 0] > 70.0 and abs(scene.agent_xy[scene.slot[100, 0], 1]) < 1e-6
    assert curvature_at_start(shapely.LineString(circle(20.0, 1.0))) == pytest.approx(1 / 20, rel=1e-3)
    assert curvature_at_start(shapely.LineString([(0, 0), (10, 0)])) == 0.0


def test_a_vehicle_whose_snapped_box_overlaps_the_ego_or_another_agent_is_dropped():
    """build_idm_agents_on_map_rails: car 0 at y = 0.5 snaps onto the baseline (y = 0); car 1 overlaps the ego's
    box and car 2 overlaps car 0's snapped box: both dropped, and, as every vehicle that is no agent, they leave the
    scene from the start. A car off every lane (y = 30) is no agent either."""
    agents, scene, _ = build(free_road(), [(0.0, 0.5, 5.0), (40.0, 0.0, 5.0), (2.0, -0.5, 5.0), (80.0, 30.0, 0.0)],
                             11, ego=ego_box(41.0, 0.0))
    assert agents.tracks == [0]
    assert scene.agent_xy[scene.slot[0, 0]] == pytest.approx([0.0, 0.0])
    assert (scene.slot[:, 1:] == -1).all() and (scene.slot[:, 0] >= 0).all()


def test_agents_beyond_100_m_of_the_ego_are_removed():
    """_filter_agents_out_of_range: with the ego's centre moved 150 m away at frame 1, the agent leaves the scene
    from frame 2 on, for good (the ego back beside it changes nothing)."""
    agents, scene, _ = build(free_road(), [(0.0, 0.0, 5.0)], 11)
    assert agents.step(scene, 0, ego_box(0.0), 0.0) == []
    assert agents.step(scene, 1, ego_box(150.0, 0.0), 0.0) == [0]
    agents.step(scene, 2, ego_box(0.0), 0.0)
    assert (scene.slot[:2, 0] >= 0).all() and (scene.slot[2:, 0] == -1).all() and agents.agents == []


def test_lane_graph_agents_drive_the_nuplan_sample_and_the_report_names_cls_r(shards, cfg_eval, tmp_path):
    """On the small nuPlan sample: lane-graph agents leave their logged boxes and move, and an evaluation with them
    reports nuPlan's score as cls_r (not cls_nr, which is the log-replayed agents' score)."""
    scenes = load_scenes(shards / "nuplan" / "mini", 20, 13, 20, 40, 2)
    cfg = SimulationConfig(reactive_agents=True, reactive_model="lane_graph", footprint=PACIFICA)
    simulator = Simulator(InputSpec(), cfg, load_maps(shards / "nuplan", 20, 13))
    rollout = simulator.run(scenes, LogReplayPolicy(DT), seed=0)
    boxes, valid = rollout.agent_boxes, rollout.agent_valid
    moved = np.linalg.norm(boxes[:, -2, :, :2] - boxes[:, 21, :, :2], axis=-1)[valid[:, -2] & valid[:, 21]]
    assert moved.max() > 5.0
    out = evaluate(cfg_eval(tmp_path, "nuplan", "policy=log_replay", "num_scenes=2", "simulation.horizon_s=4.0",
                            "simulation.reactive_agents=true", "simulation.reactive_model=lane_graph"))
    report = json.loads((out / "report.json").read_text())
    assert report["reactive_model"] == "lane_graph" and 0.0 <= report["cls_r"] <= 1.0
    assert "cls_nr" not in report and "cls_r" in report["references"]["constant_velocity"]
    assert "CLS-R" in (out / "report.md").read_text()


def test_a_scene_whose_map_has_no_lane_polygons_replays_the_log_with_one_warning(caplog):
    """Two scenes on a map without lane polygons, beside one with them: one warning line, and the parked car,
    which a lane-graph agent would drive off, stays where the log has it."""
    road = free_road()
    bare = replace(road, lane_polygons=np.zeros(0, object))
    arrays = scene_arrays(bare, straight_log(0.0, 5.0, 2.0), parked=[(20.0, 0.0)])
    cfg = SimulationConfig(reactive_agents=True, reactive_model="lane_graph", footprint=PACIFICA)
    simulator = Simulator(InputSpec(), cfg, {"road": road, "bare": bare})
    with caplog.at_level(logging.WARNING, "pipelines.closed_loop.simulator"):
        rollout = simulator.run([EvalScene(f"log/scene-{i}", "bare", arrays, 0, arrays.num_frames) for i in range(2)],
                                LogReplayPolicy(DT), seed=0)
    warned = [r.getMessage() for r in caplog.records if r.name == "pipelines.closed_loop.simulator"]
    assert len(warned) == 1 and "bare" in warned[0] and "replay the log" in warned[0]
    assert rollout.agent_valid[:, :, 0].all() and (rollout.agent_boxes[:, :, 0, 0] == 20.0).all()


def test_lane_graph_agents_on_maps_without_lane_polygons_are_an_input_error(shards):
    with pytest.raises(InputError, match="reactive_model=lane_graph"):
        Simulator(InputSpec(), SimulationConfig(reactive_agents=True, reactive_model="lane_graph"),
                  load_maps(shards / "lyft", 20, 13))

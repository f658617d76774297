"""The nuPlan devkit's IDM planner as a closed-loop policy (pipelines/closed_loop/idm_planner.py, lane_route.py): the
IDM formula against a transcription of ``IDMPolicy.idm_model``, hand-built roads driven through the simulator whose
outcomes follow from the devkit's rules (free road, a parked leader, a red light), the route's breadth-first search at
a fork, the documented fallbacks, and ``policy=idm`` on the small sample."""

from __future__ import annotations

import json
import logging
import math
from dataclasses import replace

import numpy as np
import pytest
from shapely.geometry import Polygon

from core.config import compose_config
from core.contract import InputSpec
from core.errors import InputError
from core.scene import Category, LightState, MapArrays, SceneArrays, resample_polyline
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.idm_planner import IDMPlannerConfig, IDMPlannerPolicy, idm_model_acceleration
from pipelines.closed_loop.lane_route import lane_path, planner_map
from pipelines.closed_loop.scenes import EvalScene
from pipelines.closed_loop.simulator import SimulationConfig, Simulator
from pipelines.evaluation import check_arguments, evaluate
from pipelines.features import index_scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PACIFICA = EgoFootprint(5.176, 2.297, 1.461)  # conf/footprint/nuplan.yaml: poses are the rear axle
FRONT = PACIFICA.centre_offset + PACIFICA.length / 2  # rear axle to front bumper
CFG = IDMPlannerConfig()
DT = 0.1
LOGGER = "pipelines.closed_loop.idm_planner"


def lane(points: list[tuple[float, float]], half_width: float = 2.0) -> tuple[np.ndarray, Polygon]:
    """A lane along a polyline: its geometry [20, 6] (centre, left, right) and polygon."""
    centre = resample_polyline(np.asarray(points, float), 20)
    tangent = np.gradient(centre, axis=0)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]]) / np.linalg.norm(tangent, axis=1)[:, None]
    left, right = centre + half_width * normal, centre - half_width * normal
    return np.concatenate([centre, left, right], axis=1), Polygon(np.concatenate([left, right[::-1]]))


def road_map(lanes: dict[str, tuple[list, str, float]], successors: list[tuple[str, str]],
             lights: tuple[str, ...] = ()) -> MapArrays:
    """A map of lanes {id: (polyline, roadblock, speed limit)} with successor links (and their predecessors)."""
    ids = list(lanes)
    geometry, polygons = zip(*(lane(points) for points, _, _ in lanes.values()), strict=True)
    links = [(r, ids.index(a), ids.index(b)) for a, b in successors for r, (a, b) in ((0, (a, b)), (1, (b, a)))]
    return MapArrays(np.stack(geometry), np.array([i in lights for i in ids]), {i: n for n, i in enumerate(ids)},
                     np.zeros((0, 13, 2)), lane_links=np.array(links, np.int32).reshape(-1, 3),
                     lane_speed_limit=np.array([limit for _, _, limit in lanes.values()], float),
                     lane_polygons=np.array(polygons, object),
                     lane_roadblock=np.array([block for _, block, _ in lanes.values()], object))


def straight_road(speed_limit: float = 12.0) -> MapArrays:
    """lane_a (x -50 .. 150) -> connector_ab (150 .. 160, a traffic light) -> lane_b (160 .. 1000), along y = 0."""
    return road_map({"lane_a": ([(-50, 0), (150, 0)], "1", speed_limit),
                     "connector_ab": ([(150, 0), (160, 0)], "2", speed_limit),
                     "lane_b": ([(160, 0), (1000, 0)], "3", speed_limit)},
                    [("lane_a", "connector_ab"), ("connector_ab", "lane_b")], lights=("connector_ab",))


def scene_arrays(map_arrays: MapArrays, ego_xy: np.ndarray, route: tuple[str, ...] = ("1", "2", "3"),
                 parked: list[tuple[float, float]] = (), red: str | None = None) -> SceneArrays:
    """A scene as the shards give it (``index_scene``): the logged ego's rear axle at ``ego_xy`` [F, 2] heading +x,
    vehicles 4.5 x 1.8 parked at ``parked`` (x, y) in every frame, lane ``red``'s light red in every frame."""
    frames = len(ego_xy)
    n = len(parked)
    light_rows = [] if red is None else [map_arrays.lane_index[red]]
    yaw = np.arctan2(*np.gradient(ego_xy, axis=0)[:, ::-1].T)
    arrays = index_scene(
        ego_xy=ego_xy, ego_yaw=yaw, timestamp_ns=(np.arange(frames) * DT * 1e9).astype(np.int64), goal=ego_xy[-1],
        agent_frame=np.repeat(np.arange(frames, dtype=np.int32), n), agent_track=np.tile(np.arange(n), frames),
        agent_xy=np.tile(np.asarray(parked, float).reshape(-1, 2), (frames, 1)), agent_yaw=np.zeros(frames * n),
        agent_velocity=np.zeros((frames * n, 2)), agent_category=np.full(frames * n, Category.VEHICLE, np.int8),
        agent_extent=np.tile([4.5, 1.8], (frames * n, 1)),
        light_frame=np.repeat(np.arange(frames, dtype=np.int32), len(light_rows)),
        light_lane_index=np.tile(np.array(light_rows, np.int64), frames),
        light_state=np.full(frames * len(light_rows), LightState.RED, np.int8),
        lane_geometry=map_arrays.lane_geometry, lane_has_light=map_arrays.lane_has_light,
        crosswalks=map_arrays.crosswalks, margin_m=80.0, lane_links=map_arrays.lane_links)
    return replace(arrays, route_roadblocks=route)


def straight_log(x0: float, speed: float, seconds: float) -> np.ndarray:
    """[F, 2] the logged ego at ``speed`` along y = 0 from x0 (only its first frames matter: the start state)."""
    return np.column_stack([x0 + speed * DT * np.arange(round(seconds / DT) + 1), np.zeros(round(seconds / DT) + 1)])


def drive(map_arrays: MapArrays, arrays: SceneArrays) -> tuple[np.ndarray, np.ndarray, IDMPlannerPolicy]:
    """The IDM planner driving the scene from its first frame: rear-axle poses [F, 3] and speeds [F - 1]."""
    policy = IDMPlannerPolicy({"road": map_arrays}, PACIFICA)
    simulator = Simulator(InputSpec(), SimulationConfig(footprint=PACIFICA))
    rollout = simulator.run([EvalScene("log/scene", "road", arrays, 0, arrays.num_frames)], policy, seed=0)
    pose = rollout.sim_pose[0]
    return pose, np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1) / DT, policy


@pytest.mark.parametrize("v, v_lead, gap, target", [(5.0, 0.0, 30.0, 10.0), (12.0, 8.0, 20.0, 10.0),
                                                    (3.0, 6.0, 0.4, 13.4), (0.0, 0.0, 1e6, 10.0)])
def test_the_idm_acceleration_is_the_devkits_idm_model(v, v_lead, gap, target):
    """idm_policy.py's idm_model, transcribed: s* = s0 + v T + v (v - v_lead) / (2 sqrt(a b)), s clamped to s0."""
    s_star = 1.0 + v * 1.5 + v * (v - v_lead) / (2 * math.sqrt(1.0 * 3.0))
    expected = 1.0 * (1 - (v / target) ** 4 - (s_star / max(gap, 1.0)) ** 2)
    assert idm_model_acceleration(np.array(v), np.array(v_lead), np.array(gap), np.array(target), CFG) == \
        pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("speed_limit, target", [(12.0, 12.0), (np.nan, 10.0)])
def test_on_a_free_road_the_speed_approaches_the_speed_limit(speed_limit, target, caplog):
    """From 5 m/s with nothing ahead the ego accelerates to the starting lane's limit (no limit: the 10 m/s target
    velocity, with one warning) and keeps to the centreline. IDM free road: dv/dt = 1 - (v / v0)^4 - (s*/s)^2 with
    the path's end 700+ m away; after 30 s v is within 0.2 m/s of v0, and never above it."""
    road = straight_road(speed_limit)
    with caplog.at_level(logging.WARNING, LOGGER):
        pose, speed, _ = drive(road, scene_arrays(road, straight_log(0.0, 5.0, 30.0)))
    assert speed[0] == pytest.approx(5.0, abs=0.05)
    assert target - 0.2 < speed[-1] <= target + 1e-6 and speed.max() <= target + 1e-6
    assert np.abs(pose[:, 1]).max() < 1e-6
    warned = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    assert len(warned) == (0 if np.isfinite(speed_limit) else 1)
    assert all("no speed limit" in line for line in warned)


def test_a_parked_car_ahead_stops_the_ego_min_gap_behind_it():
    """A vehicle parked on the lane (centre x = 80, 4.5 m long): the ego at 8 m/s brakes and comes to rest with its
    front bumper min_gap_to_lead_agent (1 m: IDM's standstill equilibrium s = s0) behind the car's rear, never
    touching it."""
    road = straight_road()
    pose, speed, _ = drive(road, scene_arrays(road, straight_log(0.0, 8.0, 25.0), parked=[(80.0, 0.0)]))
    gap = (80.0 - 4.5 / 2) - (pose[:, 0] + FRONT)
    assert gap.min() > 0.0
    assert speed[-10:].max() < 0.05
    assert gap[-1] == pytest.approx(CFG.min_gap_to_lead_agent, abs=0.3)


@pytest.mark.parametrize("light", ["red", "green"])
def test_a_red_light_on_the_next_connector_stops_the_ego_before_it(light):
    """The connector at x = 150 .. 160 has a red light: the ego comes to rest min_gap before its polygon (the
    devkit inserts a red connector of the route into the occupancy map as a stopped object). Green: it drives on."""
    road = straight_road()
    arrays = scene_arrays(road, straight_log(100.0, 8.0, 25.0), red="connector_ab" if light == "red" else None)
    pose, speed, _ = drive(road, arrays)
    front = pose[:, 0] + FRONT
    if light == "red":
        assert front.max() < 150.0 and speed[-10:].max() < 0.05
        assert 150.0 - front[-1] == pytest.approx(CFG.min_gap_to_lead_agent, abs=0.3)
    else:
        assert front[-1] > 200.0


def fork() -> MapArrays:
    """lane_a (x -50 .. 50) forks into connector_l (to y = +10, roadblock L) then lane_l, and connector_r (to
    y = -10, roadblock R) then lane_r."""
    return road_map({"lane_a": ([(-50, 0), (50, 0)], "1", 10.0),
                     "connector_l": ([(50, 0), (70, 10)], "L", 8.0),
                     "connector_r": ([(50, 0), (70, -10)], "R", 8.0),
                     "lane_l": ([(70, 10), (300, 10)], "4", 10.0),
                     "lane_r": ([(70, -10), (300, -10)], "5", 10.0)},
                    [("lane_a", "connector_l"), ("lane_a", "connector_r"), ("connector_l", "lane_l"),
                     ("connector_r", "lane_r")])


START_BOX = np.array([0.0, 0.0, 0.0, PACIFICA.length, PACIFICA.width])  # the ego's footprint on lane_a at x = 0


@pytest.mark.parametrize("route, edges", [(("1", "L", "4"), ("lane_a", "connector_l", "lane_l")),
                                          (("1", "R", "5"), ("lane_a", "connector_r", "lane_r"))])
def test_the_route_search_follows_the_route_roadblocks_at_a_fork(route, edges):
    """Breadth first from the lane holding the ego, successors restricted to the route's roadblocks' lanes, to the
    last roadblock at depth 3: the branch the route names. The path is the centrelines laid end to end, with the
    speed limit of each point's lane."""
    path = lane_path(planner_map(fork()), route, START_BOX, START_BOX[None, :2], CFG.target_velocity)
    assert path.edges == edges and path.fallbacks == ()
    assert path.xy[-1] == pytest.approx([300.0, 10.0 if "L" in route else -10.0])
    assert path.speed_limit[0] == 10.0 and set(path.speed_limit) == {10.0, 8.0}
    assert path.arc[-1] == pytest.approx(100.0 + math.hypot(20, 10) + 230.0)


def test_a_start_in_the_second_roadblock_searches_one_level_less():
    """The ego already in connector_l (the route's second roadblock) and, beside the road, nearest it: the target
    depth is one less (the devkit's offset), so lane_l is reached at depth 2 and the route found."""
    for box in ([60.0, 5.0, 0.46, PACIFICA.length, PACIFICA.width], [60.0, 12.0, 0.46, PACIFICA.length, 1.0]):
        box = np.array(box)
        path = lane_path(planner_map(fork()), ("1", "L", "4"), box, box[None, :2], CFG.target_velocity)
        assert path.edges == ("connector_l", "lane_l") and path.fallbacks == ()


def test_an_unreachable_route_end_follows_the_longest_route_found():
    """Route 1, L, 5: lane_r's roadblock is not reachable through connector_l, whose successor lane_l is not on the
    route: the search ends at depth 2 and the path is the longest found (the devkit's fallback), flagged."""
    path = lane_path(planner_map(fork()), ("1", "L", "5"), START_BOX, START_BOX[None, :2], CFG.target_velocity)
    assert path.edges == ("lane_a", "connector_l") and path.fallbacks == ("route_not_found",)


def test_without_a_route_the_path_follows_the_logged_lanes_and_warns_once(caplog):
    """No route (a Lyft scene, or a nuPlan one without roadblocks): the candidates are the lanes the logged ego
    passes through (near the fork it lies in both connectors), and the deepest path among them is the logged branch.
    Two such scenes: one warning line."""
    road = fork()
    log = np.concatenate([straight_log(-20.0, 10.0, 7.0), np.column_stack([np.linspace(52, 70, 10),
                                                                           np.linspace(-1, -10, 10)]),
                          np.column_stack([np.linspace(75, 200, 20), np.full(20, -10.0)])])
    arrays = scene_arrays(road, log, route=())
    policy = IDMPlannerPolicy({"road": road}, EgoFootprint(PACIFICA.length, PACIFICA.width))
    with caplog.at_level(logging.WARNING, LOGGER):
        policy.reset([EvalScene(f"log/scene-{i}", "road", arrays, 0, arrays.num_frames) for i in range(2)], 0)
    assert [p.edges for p in policy.paths] == [("lane_a", "connector_r", "lane_r")] * 2
    assert policy.fallbacks["no_route"] == ["log/scene-0", "log/scene-1"]
    warned = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    assert len(warned) == 1 and "log/scene-0" in warned[0] and "no route" in warned[0]


def test_policy_idm_evaluates_the_nuplan_sample_beside_the_references(cfg_eval, tmp_path):
    out = evaluate(cfg_eval(tmp_path, "nuplan", "policy=idm", "num_scenes=3", "simulation.horizon_s=4.0"))
    report = json.loads((out / "report.json").read_text())
    assert report["policy"] == "idm" and report["num_scenes"] == 3 and report["deterministic"] is True
    assert set(report["references"]) == {"constant_velocity", "log_replay"}
    assert 0.0 <= report["cls_nr"] <= 1.0 and report["scene_steps_per_s"] > 0
    assert (out / "per_scene.csv").is_file() and (out / "report.md").is_file()


def test_policy_idm_on_lyft_takes_the_fallbacks_and_says_so_once(cfg_eval, tmp_path, caplog):
    """Lyft has no routes, speed limits or lane polygons: the planner follows the logged lanes at 10 m/s and one
    warning line says so for both scenes."""
    with caplog.at_level(logging.WARNING, LOGGER):
        out = evaluate(cfg_eval(tmp_path, "lyft", "policy=idm", "split=train", "num_scenes=2"))
    assert json.loads((out / "report.json").read_text())["num_scenes"] == 2
    warned = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    assert len(warned) == 1 and "no route" in warned[0] and "no speed limit" in warned[0]


def test_policy_idm_is_closed_loop_only():
    with pytest.raises(InputError, match="policy=idm is a closed-loop planner"):
        check_arguments(compose_config("evaluate", ["policy=idm", "mode=open_loop"]))

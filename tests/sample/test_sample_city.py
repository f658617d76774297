"""Realism of the simulated sample city, checked on its tracks with independent geometry (shapely)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from pipelines.sample.city import AgentKind, Signal
from pipelines.sample.road_network import SIDE_DIRECTION, build_road_map, movements, signal_of

VEHICLE_KINDS = (AgentKind.CAR, AgentKind.VAN, AgentKind.TRUCK, AgentKind.BUS, AgentKind.CYCLIST)


def box_polygons(position: np.ndarray, yaw: np.ndarray, extent: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = extent[:, 0] / 2, extent[:, 1] / 2
    local = np.stack([np.stack([hl, hw], 1), np.stack([-hl, hw], 1), np.stack([-hl, -hw], 1),
                      np.stack([hl, -hw], 1)], 1)
    world = np.stack([c[:, None] * local[..., 0] - s[:, None] * local[..., 1],
                      s[:, None] * local[..., 0] + c[:, None] * local[..., 1]], -1) + position[:, None]
    return shapely.polygons(world)


def moving_vehicles(tracks) -> np.ndarray:
    return np.isin(tracks.kind, VEHICLE_KINDS) & ~tracks.parked


def test_no_two_boxes_ever_overlap(sample_city):
    tr = sample_city.tracks
    overlaps = []
    for k in range(0, tr.num_steps, 2):  # every 10 Hz frame
        idx = np.flatnonzero(tr.present[k])
        polys = box_polygons(tr.position[k, idx], tr.yaw[k, idx], tr.extent[idx])
        a, b = shapely.STRtree(polys).query(polys, predicate="intersects")
        overlaps += [(k, idx[i], idx[j]) for i, j in zip(a, b, strict=True) if i < j]
    assert overlaps == []


def test_speeds_and_accelerations_are_bounded(sample_city):
    tr = sample_city.tracks
    frames = tr.position[::2]  # 10 Hz, as the Lyft release
    velocity = np.diff(frames, axis=0) / (2 * tr.dt)
    accel = np.linalg.norm(np.diff(velocity, axis=0), axis=2) / (2 * tr.dt)
    speed = np.linalg.norm(velocity, axis=2)
    assert speed.max() <= 15.0
    moving = ~tr.parked & (tr.kind != AgentKind.UNKNOWN)
    assert accel[:, moving].max() <= 4.0 + 1e-6
    vehicles = moving_vehicles(tr) & (tr.kind != AgentKind.CYCLIST)
    assert 2.0 < speed[:, vehicles].mean() < 12.0  # traffic moves, but queues at red lights exist


def test_extents_are_realistic(sample_city):
    tr = sample_city.tracks
    for kind, (lo, hi) in {AgentKind.CAR: (4.0, 5.2), AgentKind.BUS: (10.0, 13.0),
                           AgentKind.PEDESTRIAN: (0.3, 0.9), AgentKind.CYCLIST: (1.5, 2.0)}.items():
        lengths = tr.extent[tr.kind == kind, 0]
        assert len(lengths) > 0 and lengths.min() >= lo and lengths.max() <= hi, kind


def test_vehicles_stay_on_lanes(sample_city):
    """Every moving vehicle's centre lies inside a lane polygon (between its boundaries)."""
    lanes = build_road_map().lanes.values()
    area = shapely.union_all([shapely.Polygon(np.vstack([ln.left_boundary, ln.right_boundary[::-1]]))
                              for ln in lanes]).buffer(0.05)
    tr = sample_city.tracks
    pts = tr.position[::10][:, moving_vehicles(tr)].reshape(-1, 2)
    inside = shapely.contains_xy(area, pts[:, 0], pts[:, 1])
    assert inside.all(), pts[~inside][:5]


def _exit_side(position: np.ndarray, after: int) -> str | None:
    """The arm a vehicle leaves the intersection by: where it first is 25 m from the centre after a step."""
    far = np.flatnonzero(np.linalg.norm(position[after:], axis=1) > 25.0)
    if len(far) == 0:
        return None
    p = position[after + far[0]]
    return max(SIDE_DIRECTION, key=lambda side: float(np.dot(SIDE_DIRECTION[side], p)))


def test_red_lights_are_obeyed(sample_city):
    """No front bumper crosses a stop line while the light of the movement it then makes is red."""
    road_map, tr = sample_city.road_map, sample_city.tracks
    vehicles = np.flatnonzero(moving_vehicles(tr))
    heading = np.stack([np.cos(tr.yaw[:, vehicles]), np.sin(tr.yaw[:, vehicles])], -1)
    front = tr.position[:, vehicles] + heading * (tr.extent[vehicles, 0] / 2)[None, :, None]
    column = {sid: k for k, sid in enumerate(sample_city.signal_ids)}
    crossings, violations = 0, []
    for side in SIDE_DIRECTION:
        a, b = road_map.traffic_lights[signal_of(side, "straight")].stop_line
        across = (b - a) / np.linalg.norm(b - a)
        inward = -SIDE_DIRECTION[side]  # approaching from that side means driving towards the centre
        along = (front - a) @ inward
        lateral = (front - a) @ across
        on_approach = (lateral > 0) & (lateral < np.linalg.norm(b - a))
        crossed = (along[:-1] < 0) & (along[1:] >= 0) & on_approach[1:] & on_approach[:-1]
        exits = {v: k for v, k in ((turn, ex) for turn, ex in movements(side).items())}
        for k, j in zip(*np.nonzero(crossed), strict=True):
            exit_side = _exit_side(tr.position[:, vehicles[j]], k + 1)
            if exit_side is None:
                continue
            turn = next(t for t, ex in exits.items() if ex == exit_side)
            crossings += 1
            if sample_city.signal_states[k + 1, column[signal_of(side, turn)]] == Signal.RED:
                violations.append((k, vehicles[j], side, turn))
    assert violations == []
    assert crossings > 20  # the check saw real traffic through the intersection


def test_signals_cycle_green_yellow_red(sample_city):
    for k in range(len(sample_city.signal_ids)):
        states = sample_city.signal_states[:, k]
        changes = states[1:][states[1:] != states[:-1]]
        assert set(np.unique(states)) == {Signal.GREEN, Signal.YELLOW, Signal.RED}
        before = states[:-1][states[1:] != states[:-1]]
        for prev, new in zip(before, changes, strict=True):
            assert (prev, new) in {(Signal.GREEN, Signal.YELLOW), (Signal.YELLOW, Signal.RED),
                                   (Signal.RED, Signal.GREEN)}


def test_pedestrians_walk_on_crosswalks_only_when_all_vehicle_lights_are_red(sample_city):
    road_map, tr = sample_city.road_map, sample_city.tracks
    crosswalks = shapely.union_all([shapely.Polygon(c.polygon) for c in road_map.crosswalks.values()])
    roads = shapely.union_all([shapely.Polygon(r) for r in road_map.road_segments.values()]
                              + [shapely.Polygon(p) for p in road_map.intersections.values()])
    peds = np.flatnonzero(tr.kind == AgentKind.PEDESTRIAN)
    pos = tr.position[:, peds]
    on_road = shapely.contains_xy(roads, pos[..., 0], pos[..., 1])
    on_crosswalk = shapely.contains_xy(crosswalks, pos[..., 0], pos[..., 1])
    assert not (on_road & ~on_crosswalk).any()  # pedestrians never walk on the carriageway
    all_red = (sample_city.signal_states == Signal.RED).all(axis=1)
    assert (on_road.any(axis=1) <= all_red).all()
    assert on_road.any()  # somebody does cross


def test_traffic_has_the_expected_mix(sample_city):
    tr = sample_city.tracks
    kinds = set(np.unique(tr.kind))
    assert {AgentKind.CAR, AgentKind.CYCLIST, AgentKind.PEDESTRIAN, AgentKind.UNKNOWN} <= kinds
    assert tr.parked.sum() >= 10
    unknown = tr.kind == AgentKind.UNKNOWN
    assert (tr.confidence[unknown] < 0.5).all() and (tr.confidence[~unknown] >= 0.5).all()
    assert 0.05 < tr.present[:, unknown].mean() < 0.95  # unknown detections flicker


@pytest.mark.parametrize("radius", [50.0])
def test_hosts_see_20_to_60_agents(sample_city, radius):
    """Median over each host's drive of the agents within ``radius`` m, as in real logs."""
    tr = sample_city.tracks
    for host in sample_city.hosts:
        d = np.linalg.norm(tr.position - tr.position[:, host.agent_index: host.agent_index + 1], axis=2)
        count = ((d < radius) & tr.present).sum(axis=1) - 1
        assert 20 <= np.median(count) <= 60, (host.agent_index, np.median(count))
        assert np.percentile(count, 5) >= 10


def test_lane_changes_happen(sample_city):
    """Some vehicles switch between the lanes of one lane group (nearest centre line, sampled at 1 Hz)."""
    lanes = [ln for ln in sample_city.road_map.lanes.values() if not ln.is_connector]
    tree = shapely.STRtree([shapely.LineString(ln.centerline) for ln in lanes])
    tr = sample_city.tracks
    vehicles = np.flatnonzero(moving_vehicles(tr))
    pos = tr.position[::20][:, vehicles]
    nearest = tree.query_nearest(shapely.points(pos.reshape(-1, 2)), all_matches=False)[1].reshape(pos.shape[:2])
    group = np.array([ln.group_id for ln in lanes])[nearest]
    index = np.array([ln.lane_index for ln in lanes])[nearest]
    changed = (group[1:] == group[:-1]) & (index[1:] != index[:-1])
    assert changed.any(axis=0).sum() >= 3

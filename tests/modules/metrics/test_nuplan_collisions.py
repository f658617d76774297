"""no_ego_at_fault_collisions on hand-built situations; each expected value follows from the devkit's rule
(evaluation_metrics/common/no_ego_at_fault_collisions.py), derived in the comments."""

from __future__ import annotations

import numpy as np
import pytest
from nuplan_scenes import DT, ego_trace, lane, moving_box, objects, two_lane_map
from shapely.geometry import Point, box

from modules.metrics.nuplan.collisions import NuplanCollisionType, at_fault_collisions
from modules.metrics.nuplan.routes import common_or_connected, corners_route, in_common_or_connected
from modules.metrics.nuplan.trace import EgoTrace, ObjectTrace, ShapelyMap, box_polygons

T = 20


def _overlaps(ego: EgoTrace, track_boxes: np.ndarray, frame: int) -> bool:
    """Independent overlap test: shapely on the two boxes built from their centres."""
    e = ego.center[frame]
    ego_poly = box(e[0] - 2, e[1] - 1, e[0] + 2, e[1] + 1)  # yaw 0 in these scenes
    b = track_boxes[frame]
    return ego_poly.intersects(box(b[0] - b[3] / 2, b[1] - b[4] / 2, b[0] + b[3] / 2, b[1] + b[4] / 2))


def test_rear_collision_while_stopped_is_not_at_fault():
    # Ego stopped at centre (0, 0); a car behind drives at 5 m/s into its rear. The ego's speed 0 <= 0.05 m/s, so
    # _get_collision_type says STOPPED_EGO_COLLISION, which classify_at_fault_collisions never counts: score 1.
    ego = ego_trace(np.zeros(T), speed=0.0)
    car = moving_box(-6.0, 0.0, 5.0, 0.0, T)
    assert any(_overlaps(ego, car, t) for t in range(T))
    res = at_fault_collisions(ego, objects([{"boxes": car, "velocity": (5.0, 0.0), "category": "vehicle",
                                             "id": "car"}]), two_lane_map())
    assert [c.kind for c in res.collisions] == [NuplanCollisionType.STOPPED_EGO]
    assert not res.collisions[0].at_fault and res.score == 1.0


def test_rear_collision_while_moving_is_not_at_fault():
    # Ego at 2 m/s, a car behind at 6 m/s: both move, the car's centre is 180 deg off the ego's heading (> 150):
    # ACTIVE_REAR_COLLISION, not at fault: score 1.
    ego = ego_trace(2.0 * np.arange(T) * DT)
    car = moving_box(-6.0, 0.0, 6.0, 0.0, T)
    res = at_fault_collisions(ego, objects([{"boxes": car, "velocity": (6.0, 0.0), "category": "vehicle",
                                             "id": "car"}]), two_lane_map())
    assert [c.kind for c in res.collisions] == [NuplanCollisionType.ACTIVE_REAR] and res.score == 1.0


def test_front_collision_while_moving_is_at_fault():
    # Ego centre x = 0.5 t (5 m/s), a car ahead x = 8 + 0.2 t (2 m/s): gap 4 - 0.3 t closes at frame 14, where the
    # ego's front edge x = 9 lies inside the car's box [8.8, 12.8]: ACTIVE_FRONT_COLLISION, at fault, a vehicle:
    # max(0, 1 - 1 / (0 + 1)) = 0.
    ego = ego_trace(0.5 * np.arange(T))
    car = moving_box(8.0, 0.0, 2.0, 0.0, T)
    first = next(t for t in range(T) if _overlaps(ego, car, t))
    assert first == 14
    res = at_fault_collisions(ego, objects([{"boxes": car, "velocity": (2.0, 0.0), "category": "vehicle",
                                             "id": "car"}]), two_lane_map())
    assert [(c.frame, c.kind, c.at_fault) for c in res.collisions] == [(14, NuplanCollisionType.ACTIVE_FRONT, True)]
    assert res.score == 0.0 and res.at_fault_vehicle == 1
    # delta_v: 0.5 * sqrt(5^2 + 2^2 - 2 * 5 * 2 * cos 0) = 0.5 * 3
    assert res.collisions[0].delta_v == pytest.approx(1.5)


def test_pedestrian_hit_is_zero():
    # A pedestrian standing (0 m/s: a stopped track) ahead of the moving ego: STOPPED_TRACK_COLLISION, at fault, a VRU:
    # score 0.
    ego = ego_trace(0.5 * np.arange(T))
    ped = np.tile([6.0, 0.0, 0.0, 0.5, 0.5], (T, 1))
    res = at_fault_collisions(ego, objects([{"boxes": ped, "category": "pedestrian", "id": "p"}]), two_lane_map())
    assert res.collisions[0].kind is NuplanCollisionType.STOPPED_TRACK and res.at_fault_vru == 1 and res.score == 0.0


def test_static_objects_half_then_zero():
    # A traffic cone ahead is a static object (StaticObject, no Agent): STOPPED_TRACK_COLLISION, at fault. Objects
    # allow max_violation_threshold_object = 1: one collision scores 1 - 1/2 = 0.5, two score max(0, 1 - 2/2) = 0.
    ego = ego_trace(0.5 * np.arange(T))
    cone = np.tile([6.0, 0.0, 0.0, 0.5, 0.5], (T, 1))
    barrier = np.tile([8.0, 0.5, 0.0, 0.5, 0.5], (T, 1))
    one = at_fault_collisions(ego, objects([{"boxes": cone, "category": "traffic_cone", "id": "c"}]), two_lane_map())
    assert one.at_fault_object == 1 and one.score == 0.5
    two = at_fault_collisions(ego, objects([{"boxes": cone, "category": "traffic_cone", "id": "c"},
                                            {"boxes": barrier, "category": "barrier", "id": "b"}]), two_lane_map())
    assert two.at_fault_object == 2 and two.score == 0.0


def test_collision_counted_once_per_track():
    # The ego pushes into a stopped cone for many frames: find_new_collisions records only the first frame.
    ego = ego_trace(0.5 * np.arange(T))
    cone = np.tile([6.0, 0.0, 0.0, 0.5, 0.5], (T, 1))
    res = at_fault_collisions(ego, objects([{"boxes": cone, "category": "generic_object", "id": "c"}]), two_lane_map())
    assert len(res.collisions) == 1 and sum(_overlaps(ego, cone, t) for t in range(T)) > 1


def _lateral(ego_y: float, car_y0: float):
    # Ego at 5 m/s along +x; a car keeps pace at x_ego - 1 (so the ego's front edge at x_ego + 2 misses its box
    # [x_ego - 3, x_ego + 1]) and drifts down at 5 m/s onto the ego's left side. Both move, the car's centre is ~90 deg
    # off the ego's heading: ACTIVE_LATERAL_COLLISION.
    x = 0.5 * np.arange(T)
    ego = ego_trace(x, y=ego_y)
    car = moving_box(x[0] - 1.0, car_y0, 5.0, -5.0, T)
    car[:, 0] = x - 1.0
    objs = objects([{"boxes": car, "velocity": (5.0, -5.0), "category": "vehicle", "id": "car"}])
    return ego, car, objs


def test_lateral_collision_across_two_lanes_is_at_fault():
    # Ego centre y = 2 straddles lane A (y < 2) and lane B (y > 2): its right corners are in A only, its left corners
    # in B only, A and B share no id and are not connected, so the frame is not in common or connected route objects
    # and classify_at_fault_collisions counts the lateral collision: a vehicle, score 0.
    ego, car, objs = _lateral(2.0, 5.5)
    m = two_lane_map()
    corners = ego.corners[0]
    assert [m.lanes["A"].polygon.contains(Point(*c)) for c in corners] == [False, False, True, True]
    assert [m.lanes["B"].polygon.contains(Point(*c)) for c in corners] == [True, True, False, False]
    res = at_fault_collisions(ego, objs, m)
    assert [(c.kind, c.at_fault) for c in res.collisions] == [(NuplanCollisionType.ACTIVE_LATERAL, True)]
    assert res.score == 0.0


def test_lateral_collision_inside_one_lane_is_not_at_fault():
    # Ego centre y = 0: all corners in lane A, so the frame is in a common route object and the lateral collision
    # (the car cutting in from lane B) is not at fault: score 1.
    ego, car, objs = _lateral(0.0, 3.5)
    assert any(_overlaps(ego, car, t) for t in range(T))
    res = at_fault_collisions(ego, objs, two_lane_map())
    assert [(c.kind, c.at_fault) for c in res.collisions] == [(NuplanCollisionType.ACTIVE_LATERAL, False)]
    assert res.score == 1.0


def test_lateral_collision_off_the_lanes_is_at_fault():
    # Ego centre y = -2.5: its right corners (y = -3.5) lie in no lane, so some corners are outside every lane:
    # extract_common_or_connecting_route_objs gives None, the frame is not in one lane, the lateral hit is at fault.
    ego, car, objs = _lateral(-2.5, 1.0)
    res = at_fault_collisions(ego, objs, two_lane_map())
    assert [(c.kind, c.at_fault) for c in res.collisions] == [(NuplanCollisionType.ACTIVE_LATERAL, True)]


def test_corners_in_connected_lanes_count_as_one_lane():
    # Rear corners in lane A (x < 10), front corners in its successor C: the rear corners share A, each front corner's
    # object or predecessor ({C, A}) meets the opposite rear corner's object or successor ({A, C}): connected.
    m = ShapelyMap([lane("A", -10, 10, -2, 2, outgoing=("C",)), lane("C", 10, 30, -2, 2)])
    ego = ego_trace(np.array([10.0, 10.0]), speed=0.0)
    objs = corners_route(m, ego.corners)[0]
    assert objs == [["C"], ["A"], ["A"], ["C"]]
    assert common_or_connected(m, objs) == {"A", "C"}
    assert in_common_or_connected(m, ego).all()
    # Without the link the same corners are in different lanes.
    m2 = ShapelyMap([lane("A", -10, 10, -2, 2), lane("C", 10, 30, -2, 2)])
    assert not in_common_or_connected(m2, ego).any()


def test_bad_inputs_raise():
    ego = ego_trace(0.5 * np.arange(T))
    with pytest.raises(ValueError, match="frames"):
        at_fault_collisions(ego, ObjectTrace.empty(T - 1), two_lane_map())
    with pytest.raises(ValueError, match="category"):
        objects([{"boxes": np.zeros((T, 5)), "category": "spaceship", "id": "x"}])
    bad = np.zeros((T, 1, 5))
    bad[3, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ObjectTrace(bad, np.zeros((T, 1, 2)), np.ones((T, 1), bool), ["a"], ["vehicle"])
    with pytest.raises(ValueError, match="shape"):
        ObjectTrace(np.zeros((T, 1, 5)), np.zeros((T, 2, 2)), np.ones((T, 1), bool), ["a"], ["vehicle"])


def test_polygons_match_corner_order():
    # box_polygons builds FL, RL, RR, FR: a yaw-0 box's polygon equals shapely's box.
    poly = box_polygons(np.array([1.0, 2.0, 0.0, 4.0, 2.0]))
    assert poly.equals(box(-1, 1, 3, 3))

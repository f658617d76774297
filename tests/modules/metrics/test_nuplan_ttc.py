"""time_to_collision_within_bound on converging boxes; expected values from the devkit's rule
(evaluation_metrics/common/time_to_collision_within_bound.py): constant speed along the heading, steps of 0.1 s up to
2.9 s (np.arange(0.1, 3.0, 0.1)), the first step with an overlap; the score needs every frame above 0.95 s."""

from __future__ import annotations

import math

import numpy as np
import pytest
from nuplan_scenes import ego_trace, moving_box, objects, two_lane_map

from modules.metrics.nuplan.collisions import at_fault_collisions
from modules.metrics.nuplan.ttc import time_to_collision


def _first_step(gap_m: float, closing_mps: float) -> float:
    """Hand rule: the first multiple of 0.1 s at which a gap closing at a constant speed has become an overlap."""
    return math.floor(gap_m / closing_mps / 0.1 + 1) * 0.1


def _run(ego, objs):
    m = two_lane_map()
    one_lane = np.ones(ego.num_frames, bool)
    col = at_fault_collisions(ego, objs, m, in_one_lane=one_lane)
    return time_to_collision(ego, objs, m, col, one_lane)


def _head_on(start_x: float):
    # Ego centre x = 0, 1 (10 m/s, frames 0 and 1); an oncoming car (heading pi, 10 m/s) from start_x. Gap between the
    # fronts at frame 0: (start_x - 2) - 2; it closes at 20 m/s; one frame later it is 2 m shorter.
    ego = ego_trace(np.array([0.0, 1.0]))
    car = moving_box(start_x, 0.0, -10.0, 0.0, 2, yaw=np.pi)
    return ego, objects([{"boxes": car, "velocity": (-10.0, 0.0), "category": "vehicle", "id": "car"}])


def test_meeting_in_half_a_second_violates():
    # start 13: gap 9 m -> 0.45 s, first overlapping step 0.5 s; frame 1: gap 7 m -> 0.4 s. min 0.4 <= 0.95: score 0.
    ego, objs = _head_on(13.0)
    res = _run(ego, objs)
    assert res.ttc == pytest.approx([_first_step(9, 20), _first_step(7, 20)])
    assert res.ttc == pytest.approx([0.5, 0.4])
    assert res.score == 0.0


def test_meeting_in_two_seconds_satisfies():
    # start 43: gap 39 m -> 1.95 s -> 2.0 s; frame 1: 37 m -> 1.9 s. Both > 0.95: score 1.
    ego, objs = _head_on(43.0)
    res = _run(ego, objs)
    assert res.ttc == pytest.approx([2.0, 1.9])
    assert res.score == 1.0


def test_beyond_horizon_is_inf():
    # start 63: gap 59 m -> 2.95 s, past the last step 2.9 s: inf at frame 0; frame 1: 57 m -> 2.85 s -> 2.9 s,
    # the last step checked. Score 1.
    ego, objs = _head_on(63.0)
    res = _run(ego, objs)
    assert np.isinf(res.ttc[0]) and res.ttc[1] == pytest.approx(2.9) and res.score == 1.0


def test_static_object_ahead():
    # A cone (static: speed 0) 4.5 m ahead of the ego's front at 10 m/s: 0.45 s -> 0.5 s at frame 0.
    ego = ego_trace(np.array([0.0, 1.0]))
    cone = np.tile([2.0 + 4.5 + 0.25, 0.0, 0.0, 0.5, 0.5], (2, 1))
    res = _run(ego, objects([{"boxes": cone, "category": "traffic_cone", "id": "c"}]))
    assert res.ttc[0] == pytest.approx(0.5) and res.score == 0.0


def test_stopped_ego_is_not_computed():
    # The ego at 0 m/s (<= 5e-3): the devkit leaves TTC at inf even with a car coming at it.
    ego = ego_trace(np.zeros(2), speed=0.0)
    car = moving_box(13.0, 0.0, -10.0, 0.0, 2, yaw=np.pi)
    res = _run(ego, objects([{"boxes": car, "velocity": (-10.0, 0.0), "category": "vehicle", "id": "car"}]))
    assert np.isinf(res.ttc).all() and res.score == 1.0


def test_track_behind_is_ignored():
    # A faster car right behind the ego (180 deg off its heading: not ahead) is filtered out while the ego is in one
    # lane and not in an intersection, though it would hit the ego within 0.5 s.
    ego = ego_trace(np.array([0.0, 0.5]))
    car = moving_box(-7.0, 0.0, 15.0, 0.0, 2)
    res = _run(ego, objects([{"boxes": car, "velocity": (15.0, 0.0), "category": "vehicle", "id": "car"}]))
    assert np.isinf(res.ttc).all()


def test_lateral_track_counts_only_across_lanes():
    # A car to the side (90 deg off the heading) crossing the ego's path: ignored while the ego is in one lane,
    # considered when it is not (then neither ahead nor behind is enough: "not behind").
    ego = ego_trace(np.array([0.0, 1.0]))
    car = moving_box(3.0, 6.0, 0.0, -10.0, 2, yaw=-np.pi / 2)
    objs = objects([{"boxes": car, "velocity": (0.0, -10.0), "category": "vehicle", "id": "car"}])
    m = two_lane_map()
    one = np.ones(2, bool)
    col = at_fault_collisions(ego, objs, m, in_one_lane=one)
    assert np.isinf(time_to_collision(ego, objs, m, col, one).ttc).all()
    res = time_to_collision(ego, objs, m, col, ~one)
    assert np.isfinite(res.ttc[0]) and res.score == 0.0


def test_at_fault_collision_frame_is_zero():
    # The ego drives into a stopped car ahead: the at-fault frame gets TTC 0, later frames ignore the collided car.
    ego = ego_trace(0.5 * np.arange(10))
    car = np.tile([6.5, 0.0, 0.0, 4.0, 2.0], (10, 1))
    objs = objects([{"boxes": car, "category": "vehicle", "id": "car"}])
    m = two_lane_map()
    one = np.ones(10, bool)
    col = at_fault_collisions(ego, objs, m, in_one_lane=one)
    frame = int(col.at_fault_frames[0])
    res = time_to_collision(ego, objs, m, col, one)
    assert res.ttc[frame] == 0.0 and np.isinf(res.ttc[frame + 1:]).all() and res.score == 0.0


def test_bad_lane_mask_raises():
    ego, objs = _head_on(13.0)
    m = two_lane_map()
    col = at_fault_collisions(ego, objs, m, in_one_lane=np.ones(2, bool))
    with pytest.raises(ValueError, match="in_one_lane"):
        time_to_collision(ego, objs, m, col, np.ones(3, bool))

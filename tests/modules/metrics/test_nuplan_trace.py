"""Input checks and conventions of the nuPlan metric inputs (modules/metrics/nuplan/trace.py)."""

from __future__ import annotations

import numpy as np
import pytest
from nuplan_scenes import lane

from modules.metrics.nuplan.trace import EgoTrace, MetricCategory, ShapelyMap, as_category


def _ego(**kw):
    n = 5
    args = dict(times=np.arange(n) * 0.1, rear_axle=np.zeros((n, 3)), velocity=np.zeros((n, 2)),
                acceleration=np.zeros((n, 2)), length=4.0, width=2.0, rear_axle_to_center=1.0)
    args.update(kw)
    return EgoTrace(**args)


def test_non_monotonic_times_raise():
    with pytest.raises(ValueError, match="strictly increasing"):
        _ego(times=np.array([0.0, 0.1, 0.1, 0.3, 0.4]))


def test_nan_pose_raises():
    pose = np.zeros((5, 3))
    pose[2, 1] = np.nan
    with pytest.raises(ValueError, match="rear_axle contains NaN"):
        _ego(rear_axle=pose)


def test_mismatched_shapes_raise():
    with pytest.raises(ValueError, match="velocity must have shape"):
        _ego(velocity=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="yaw_rate must have shape"):
        _ego(yaw_rate=np.zeros(3))


def test_centre_and_rear_axle():
    # The footprint centre lies rear_axle_to_center ahead of the rear axle along the heading; from_center inverts it.
    rear = np.zeros((5, 3))
    rear[:, 2] = np.pi / 2
    ego = _ego(rear_axle=rear)
    assert ego.center[0, :2] == pytest.approx([0.0, 1.0])
    back = EgoTrace.from_center(ego.times, ego.center, ego.velocity, ego.acceleration, 4.0, 2.0, 1.0)
    assert back.rear_axle == pytest.approx(rear)
    # Corners FL, RL, RR, FR of a box heading +y centred at (0, 1): FL = (-1, 3).
    assert ego.corners[0] == pytest.approx(np.array([[-1.0, 3], [-1, -1], [1, -1], [1, 3]]))


def test_categories():
    assert as_category("czone_sign") is MetricCategory.STATIC and as_category("bicycle") is MetricCategory.BICYCLE


def test_map_route_objects_prefer_a_lane():
    # A point in a lane and an overlapping connector: the lane alone; in connectors only: all of them.
    m = ShapelyMap([lane("L", 0, 10, -2, 2), lane("C1", 5, 20, -2, 2, connector=True),
                    lane("C2", 5, 20, -3, 1, connector=True)])
    assert m.route_objects_at(np.array([7.0, 0.0])) == ["L"]
    assert sorted(m.route_objects_at(np.array([15.0, 0.0]))) == ["C1", "C2"]
    assert m.route_objects_at(np.array([50.0, 0.0])) == []
    with pytest.raises(ValueError, match="unknown successors"):
        ShapelyMap([lane("L", 0, 10, -2, 2, outgoing=("X",))])

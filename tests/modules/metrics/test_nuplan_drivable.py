"""drivable_area_compliance; expected values from the devkit's rule (evaluation_metrics/common/
drivable_area_compliance.py): a corner outside every lane and the drivable area, 0.3 m or more from both the
centre's lanes and the drivable area, makes the score 0."""

from __future__ import annotations

import numpy as np
from nuplan_scenes import ego_trace, lane
from shapely.geometry import Point, box

from modules.metrics.nuplan.drivable import drivable_area_compliance
from modules.metrics.nuplan.trace import ShapelyMap

LANE = lane("A", 0, 100, -2, 2)  # the lane and (by default) the drivable area: y in [-2, 2]


def _ego(centre_y: float):
    return ego_trace(np.linspace(10, 20, 11), y=centre_y)


def test_corner_two_tenths_out_complies():
    # Centre y = 1.2, width 2: the left corners at y = 2.2, 0.2 m from the lane (shapely distance), < 0.3: score 1,
    # though the per-frame series records the corners outside.
    ego = _ego(1.2)
    assert abs(LANE.polygon.distance(Point(*ego.corners[0, 0])) - 0.2) < 1e-9
    res = drivable_area_compliance(ego, ShapelyMap([LANE]))
    assert res.score == 1.0 and not res.corners_in_drivable_area.any()


def test_corner_half_a_metre_out_violates():
    # Centre y = 1.5: the left corners 0.5 m out, >= 0.3 from the lane and from the drivable area: score 0.
    ego = _ego(1.5)
    assert abs(LANE.polygon.distance(Point(*ego.corners[0, 0])) - 0.5) < 1e-9
    res = drivable_area_compliance(ego, ShapelyMap([LANE]))
    assert res.score == 0.0 and res.far_frames.all()


def test_drivable_area_beyond_the_lanes_counts_as_inside():
    # A drivable area reaching y = 5 (a shoulder, a car park): corners 0.5 m off the lane but inside it: score 1.
    res = drivable_area_compliance(_ego(1.5), ShapelyMap([LANE], drivable_area=box(0, -2, 100, 5)))
    assert res.score == 1.0 and res.corners_in_drivable_area.all()


def test_lanes_count_as_inside_a_smaller_drivable_layer():
    # The drivable layer covers only y in [-2, 0] but the lane reaches 2: corners in a lane are inside.
    res = drivable_area_compliance(_ego(0.0), ShapelyMap([LANE], drivable_area=box(0, -2, 100, 0)))
    assert res.score == 1.0 and res.corners_in_drivable_area.all()


def test_one_bad_frame_is_enough():
    # Inside for ten frames, 0.5 m out at the last one: score 0.
    ys = np.zeros(11)
    ys[-1] = 1.5
    res = drivable_area_compliance(ego_trace(np.linspace(10, 20, 11), y=ys), ShapelyMap([LANE]))
    assert res.score == 0.0 and res.far_frames.tolist() == [False] * 10 + [True]

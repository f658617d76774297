"""ego_progress_along_expert_route and ego_is_making_progress; expected values from the devkit's rule
(evaluation_metrics/common/ego_progress_along_expert_route.py, ego_is_making_progress.py), derived in comments."""

from __future__ import annotations

import numpy as np
import pytest
from nuplan_scenes import ego_trace, lane

from modules.metrics.nuplan.progress import (
    ego_is_making_progress,
    ego_progress_along_expert_route,
    expert_route_blocks,
    progress_ratio,
)
from modules.metrics.nuplan.trace import ShapelyMap

# Two lanes in a row along +x: A on [0, 50] (roadblock RA) then B on [50, 100] (roadblock RB); baselines on y = 0.
MAP = ShapelyMap([lane("A", 0, 50, -2, 2, roadblock="RA", outgoing=("B",)), lane("B", 50, 100, -2, 2, roadblock="RB")])


def _run(ego_x, expert_x):
    return ego_progress_along_expert_route(ego_trace(np.asarray(ego_x, float)), ego_trace(np.asarray(expert_x, float)),
                                           MAP)


def test_two_metre_floor():
    # Expert moves 1 m, ego 0.5 m: min(1, max(0.5, 2) / max(1, 2)) = 2 / 2 = 1.
    res = _run(np.linspace(10, 10.5, 11), np.linspace(10, 11, 11))
    assert res.expert_progress_m == pytest.approx(1.0) and res.ego_progress_m == pytest.approx(0.5)
    assert res.ratio == 1.0 and ego_is_making_progress(res.ratio) == 1.0


def test_half_progress():
    # Expert 20 m, ego 10 m, both inside A: 10 / 20.
    res = _run(np.linspace(10, 20, 21), np.linspace(10, 30, 21))
    assert res.ratio == pytest.approx(0.5)


def test_progress_across_roadblocks():
    # Expert 40 -> 60 m, ego 40 -> 55 m: leaving RA for RB, the step is (50 - previous distance on A) + (distance on
    # B - distance on B of A's end point, 0): the plain distance driven. 15 / 20 = 0.75.
    assert [b.roadblock_id for b in expert_route_blocks(MAP, np.stack([np.linspace(40, 60, 21),
                                                                      np.zeros(21)], 1))] == ["RA", "RB"]
    res = _run(np.linspace(40, 55, 21), np.linspace(40, 60, 21))
    assert res.ego_progress_m == pytest.approx(15.0) and res.expert_progress_m == pytest.approx(20.0)
    assert res.ratio == pytest.approx(0.75)


def test_too_little_progress_fails_making_progress():
    # Expert 20 m, ego 3 m: 3 / 20 = 0.15 < 0.2: ego_is_making_progress 0.
    res = _run(np.linspace(10, 13, 21), np.linspace(10, 30, 21))
    assert res.ratio == pytest.approx(0.15) and ego_is_making_progress(res.ratio) == 0.0
    assert ego_is_making_progress(0.2) == 1.0


def test_backwards_beyond_floor_is_zero():
    # Ego 3 m backwards: total -3 < -2: ratio 0. 1.5 m backwards: max(-1.5, 2) / 20 = 0.1.
    assert _run(np.linspace(20, 17, 21), np.linspace(10, 30, 21)).ratio == 0.0
    assert _run(np.linspace(20, 18.5, 21), np.linspace(10, 30, 21)).ratio == pytest.approx(0.1)


def test_no_route_scores_one():
    # The expert is in no lane at any frame (y = 50, off the map): the devkit gives ratio 1.
    expert = ego_trace(np.linspace(10, 30, 21), y=50.0)
    res = ego_progress_along_expert_route(ego_trace(np.full(21, 10.0), speed=0.0), expert, MAP)
    assert not res.has_route and res.ratio == 1.0


def test_ratio_rule_directly():
    assert progress_ratio(30.0, 20.0) == 1.0  # saturated at 1
    assert progress_ratio(-2.0, 20.0) == pytest.approx(0.1)  # -2 is not below -2: floor 2 / 20

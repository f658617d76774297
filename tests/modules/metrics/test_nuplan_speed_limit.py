"""speed_limit_compliance; expected values by hand from the devkit's rule
(evaluation_metrics/common/speed_limit_compliance.py): 1 - sum(overspeed) * dt / (2.23 * duration)."""

from __future__ import annotations

import numpy as np
import pytest
from nuplan_scenes import ego_trace, lane

from modules.metrics.nuplan.speed_limit import speed_limit_compliance
from modules.metrics.nuplan.trace import ShapelyMap


def _ego(speed: float, frames: int = 21, x0: float = 10.0):
    return ego_trace(x0 + speed * 0.1 * np.arange(frames), speed=speed)


def test_constant_overspeed_by_hand():
    # 12 m/s in a 10 m/s lane for 21 frames (2 s): 2 m/s over at each frame; 1 - (21 * 2 * 0.1) / (2.23 * 2.0).
    res = speed_limit_compliance(_ego(12.0), ShapelyMap([lane("A", 0, 100, -2, 2, speed_limit=10.0)]))
    assert res.overspeed == pytest.approx(np.full(21, 2.0))
    assert res.score == pytest.approx(1 - 4.2 / 4.46)


def test_large_overspeed_clips_at_zero():
    # 20 m/s in a 10 m/s lane: loss 21 * 10 * 0.1 / 4.46 > 1: score 0.
    res = speed_limit_compliance(_ego(20.0), ShapelyMap([lane("A", 0, 500, -2, 2, speed_limit=10.0)]))
    assert res.score == 0.0


def test_under_the_limit_or_unknown_limit_scores_one():
    assert speed_limit_compliance(_ego(9.0), ShapelyMap([lane("A", 0, 100, -2, 2, speed_limit=10.0)])).score == 1.0
    assert speed_limit_compliance(_ego(30.0), ShapelyMap([lane("A", 0, 100, -2, 2)])).score == 1.0


def test_connector_takes_the_largest_neighbour_limit():
    # In connector C (its own limit 5 is not used) between A (10 m/s) and B (15 m/s): the limit is max(10, 15) = 15, so
    # 12 m/s complies.
    m = ShapelyMap([lane("A", -50, 0, -2, 2, speed_limit=10.0, outgoing=("C",)),
                    lane("C", 0, 60, -2, 2, speed_limit=5.0, outgoing=("B",), connector=True),
                    lane("B", 60, 120, -2, 2, speed_limit=15.0)])
    assert speed_limit_compliance(_ego(12.0), m).score == 1.0
    # At 17 m/s: 2 m/s over at each frame, as in the lane case.
    assert speed_limit_compliance(_ego(17.0), m).score == pytest.approx(1 - 4.2 / 4.46)


def test_half_the_frames_over():
    # 12 m/s for the first 11 frames (x <= 23 in the 10 m/s lane A), then lane B of 20 m/s: 11 * 2 * 0.1 / 4.46.
    m = ShapelyMap([lane("A", 0, 23.5, -2, 2, speed_limit=10.0, outgoing=("B",)),
                    lane("B", 23.5, 100, -2, 2, speed_limit=20.0)])
    res = speed_limit_compliance(_ego(12.0, x0=11.0), m)
    assert (res.overspeed > 0).sum() == 11
    assert res.score == pytest.approx(1 - 2.2 / 4.46)

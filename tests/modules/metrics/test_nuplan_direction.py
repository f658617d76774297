"""driving_direction_compliance; expected values from the devkit's rule
(evaluation_metrics/common/driving_direction_compliance.py): per-frame baseline progress summed over n + 1 entries
(n = 10 at 10 Hz), worst backward sum < 2 m: 1, < 6 m: 0.5, else 0."""

from __future__ import annotations

import numpy as np
import pytest
from nuplan_scenes import ego_trace, lane

from modules.metrics.nuplan.direction import driving_direction_compliance
from modules.metrics.nuplan.trace import ShapelyMap

MAP = ShapelyMap([lane("A", 0, 100, -2, 2)])  # baseline from x = 0 to 100: the lane runs along +x


def _backwards(metres: float, frames: int = 11):
    # Ego centre from x = 50 back to 50 - metres over `frames` frames (frames - 1 steps), heading -x.
    return driving_direction_compliance(ego_trace(np.linspace(50, 50 - metres, frames), yaw=np.pi), MAP)


@pytest.mark.parametrize(("metres", "score"), [(7.0, 0.0), (3.0, 0.5), (1.0, 1.0)])
def test_backwards_over_one_second(metres, score):
    # 11 frames = 1 s: frame 0 gives 0 (first distance stored), frames 1-10 give -metres / 10 each; the last window
    # sums all of them: -metres. 7 >= 6: 0; 2 <= 3 < 6: 0.5; 1 < 2: 1.
    res = _backwards(metres)
    assert res.min_progress_m == pytest.approx(-metres)
    assert res.score == score


def test_window_spans_eleven_steps():
    # 21 frames at 0.3 m per step backwards: a window sums n + 1 = 11 steps, 3.3 m (not 3.0): still 0.5. At 0.55 m per
    # step, 11 steps make 6.05 m >= 6: 0, although 10 steps (one second) make only 5.5 m.
    res = driving_direction_compliance(ego_trace(50 - 0.3 * np.arange(21), yaw=np.pi), MAP)
    assert res.min_progress_m == pytest.approx(-3.3) and res.score == 0.5
    res = driving_direction_compliance(ego_trace(50 - 0.55 * np.arange(21), yaw=np.pi), MAP)
    assert res.min_progress_m == pytest.approx(-6.05) and res.score == 0.0


def test_forward_driving_complies():
    res = driving_direction_compliance(ego_trace(np.linspace(10, 40, 31)), MAP)
    assert res.min_progress_m == 0.0 and res.score == 1.0


def test_off_lane_frames_give_no_direction():
    # The centre is in no lane (y = 10): every step is 0.
    res = driving_direction_compliance(ego_trace(np.linspace(50, 40, 11), y=10.0), MAP)
    assert res.score == 1.0 and not res.progress.any()

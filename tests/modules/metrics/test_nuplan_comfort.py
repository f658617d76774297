"""ego_is_comfortable; expected values from the devkit's bounds (low_level/ego_*_statistics.yaml) on signals whose
Savitzky-Golay filtering is exact (constants, straight lines)."""

from __future__ import annotations

import numpy as np
import pytest
from nuplan_scenes import ego_trace

from modules.metrics.nuplan.comfort import comfort_signals, ego_is_comfortable

N = 30


def _straight(accel):
    return ego_trace(np.linspace(0, 30, N), accel=accel)


def test_constant_acceleration_inside_bound():
    # 1.0 m/s^2 < 2.40, jerk 0, no yaw: comfortable.
    res = ego_is_comfortable(_straight(1.0))
    assert res.signals["lon_acceleration"] == pytest.approx(np.ones(N))
    assert res.score == 1.0 and all(res.within.values())


def test_acceleration_outside_bound():
    # 3.0 m/s^2 > 2.40 (max_lon_accel): not comfortable, only that signal out. Braking at -4.5 < -4.05 likewise.
    res = ego_is_comfortable(_straight(3.0))
    assert res.score == 0.0 and [k for k, v in res.within.items() if not v] == ["lon_acceleration"]
    assert ego_is_comfortable(_straight(-4.5)).within["lon_acceleration"] is False
    assert ego_is_comfortable(_straight(-4.0)).score == 1.0


def test_bounds_are_strict():
    # Exactly 2.40 is not inside (min < v < max).
    assert ego_is_comfortable(_straight(2.40)).within["lon_acceleration"] is False


def test_yaw_rate_from_heading():
    # Heading turning at 1.0 rad/s (> 0.95) vs 0.5 rad/s, with the given angular velocity 0 so the centre shift is 0.
    t = np.arange(N) * 0.1
    fast = ego_trace(np.linspace(0, 30, N), yaw=1.0 * t)
    slow = ego_trace(np.linspace(0, 30, N), yaw=0.5 * t)
    assert comfort_signals(fast)["yaw_rate"] == pytest.approx(np.ones(N))
    assert ego_is_comfortable(fast).within["yaw_rate"] is False
    assert ego_is_comfortable(slow).score == 1.0


def test_heading_wrap_is_unwrapped():
    # 0.5 rad/s crossing +-pi: phase_unwrap keeps the rate at 0.5.
    t = np.arange(N) * 0.1
    yaw = np.angle(np.exp(1j * (3.0 + 0.5 * t)))
    assert comfort_signals(ego_trace(np.linspace(0, 30, N), yaw=yaw))["yaw_rate"] == pytest.approx(np.full(N, 0.5))


def test_centre_acceleration_shift():
    # The devkit's centre acceleration: a_rear + d * (yaw_rate^2 + yaw_acc) along x. 2.0 + 1.5 * 0.9^2 = 3.215 > 2.40,
    # out; the same motion with d = 0 stays 2.0, in.
    shifted = ego_trace(np.linspace(0, 30, N), accel=2.0, yaw_rate=0.9, rear_to_center=1.5)
    assert comfort_signals(shifted)["lon_acceleration"] == pytest.approx(np.full(N, 2.0 + 1.5 * 0.81))
    assert ego_is_comfortable(shifted).within["lon_acceleration"] is False
    plain = ego_trace(np.linspace(0, 30, N), accel=2.0, yaw_rate=0.9, rear_to_center=0.0)
    assert ego_is_comfortable(plain).within["lon_acceleration"] is True


def test_longitudinal_jerk():
    # Acceleration ramping at 4.5 m/s^3 (> 4.13) from -2: lon jerk out; the magnitude's jerk stays under 8.37. The
    # devkit's even smoothing window (8, Savitzky-Golay in scipy >= 1.8) fits half a sample off inside the series, so
    # a ramp does not stay exactly straight: the jerk scatters about its slope (within 15 % here) instead of equalling
    # it. A 2 m/s^3 ramp stays inside every bound.
    n = 10
    accel = -2.0 + 4.5 * np.arange(n) * 0.1
    res = ego_is_comfortable(ego_trace(np.linspace(0, 10, n), accel=accel))
    assert np.mean(res.signals["lon_jerk"]) == pytest.approx(4.5, rel=0.05)
    assert np.abs(res.signals["lon_jerk"] - 4.5).max() < 0.15 * 4.5
    assert res.within["lon_jerk"] is False and res.within["lon_acceleration"] and res.within["jerk"]
    gentle = ego_trace(np.linspace(0, 10, n), accel=-2.0 + 2.0 * np.arange(n) * 0.1)
    assert ego_is_comfortable(gentle).score == 1.0


def test_too_few_frames_raise():
    with pytest.raises(ValueError):
        ego_is_comfortable(ego_trace(np.array([0.0, 1.0])))

"""``ego_is_comfortable``: six filtered signals of the ego, each within the devkit's bounds.

Sources: ``EgoIsComfortableStatistics.check_ego_is_comfortable`` in
nuplan/planning/metrics/evaluation_metrics/common/ego_is_comfortable.py; the sub-metrics' ``compute`` in
ego_lon_acceleration.py, ego_lat_acceleration.py, ego_yaw_rate.py, ego_yaw_acceleration.py, ego_lon_jerk.py and
ego_jerk.py (same folder); ``WithinBoundMetricBase._compute_within_bound`` in
nuplan/planning/metrics/evaluation_metrics/base/within_bound_metric_base.py; the signal extraction
(``extract_ego_acceleration``, ``extract_ego_jerk``, ``extract_ego_yaw_rate``, ``approximate_derivatives``,
``phase_unwrap``) in nuplan/planning/metrics/utils/state_extractors.py; the centre acceleration
(``DynamicCarState.center_acceleration_2d``, ``get_acceleration_shifted``) in
nuplan/common/actor_state/dynamic_car_state.py. Bounds from
nuplan/planning/script/config/common/simulation_metric/low_level/ego_*_statistics.yaml.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from modules.metrics.nuplan.trace import EgoTrace

# (min, max) open bounds, from the low_level yaml files
BOUNDS = {
    "lon_acceleration": (-4.05, 2.40),  # ego_lon_acceleration_statistics.yaml: min_lon_accel, max_lon_accel [m/s^2]
    "lat_acceleration": (-4.89, 4.89),  # ego_lat_acceleration_statistics.yaml: max_abs_lat_accel [m/s^2]
    "yaw_rate": (-0.95, 0.95),  # ego_yaw_rate_statistics.yaml: max_abs_yaw_rate [rad/s]
    "yaw_acceleration": (-1.93, 1.93),  # ego_yaw_acceleration_statistics.yaml: max_abs_yaw_accel [rad/s^2]
    "lon_jerk": (-4.13, 4.13),  # ego_lon_jerk_statistics.yaml: max_abs_lon_jerk [m/s^3]
    "jerk": (-8.37, 8.37),  # ego_jerk_statistics.yaml: max_abs_mag_jerk [m/s^3]
}
DECIMALS = 8  # the extractors round to 8 decimals
ACCEL_WINDOW, ACCEL_POLY = 8, 2  # extract_ego_acceleration's Savitzky-Golay smoothing
JERK_WINDOW, JERK_POLY = 15, 2  # extract_ego_jerk's derivative
YAW_WINDOW = 5  # approximate_derivatives' default: extract_ego_yaw_rate does not pass its window_length on
YAW_RATE_POLY, YAW_ACCEL_POLY = 2, 3  # ego_yaw_rate (deriv 1) and ego_yaw_acceleration (deriv 2, poly 3)


@dataclass(frozen=True)
class ComfortResult:
    signals: dict[str, np.ndarray]  # [T] each, the filtered signals the bounds apply to
    within: dict[str, bool]
    score: float


def smooth_acceleration(values: np.ndarray) -> np.ndarray:
    """``extract_ego_acceleration``'s filter: Savitzky-Golay, polynomial order 2, window min(8, T) (an even window,
    as the devkit passes it), rounded to 8 decimals."""
    return np.round(savgol_filter(values, polyorder=ACCEL_POLY, window_length=min(ACCEL_WINDOW, values.shape[-1])),
                    DECIMALS)


def derivative(values: np.ndarray, times_s: np.ndarray, window: int, poly: int, order: int) -> np.ndarray:
    """``approximate_derivatives``: Savitzky-Golay derivative of the given order with window min(window, T) and
    ``delta`` the mean time step, rounded to 8 decimals; T must exceed the polynomial order."""
    window = min(window, len(times_s))
    if not poly < window:
        raise ValueError(f"comfort needs more than {poly} frames for a degree-{poly} fit, got {len(times_s)}")
    dx = np.diff(times_s)
    if not (dx > 0).all():
        raise ValueError("times must be strictly increasing")
    out = savgol_filter(values, polyorder=poly, window_length=window, deriv=order, delta=float(dx.mean()))
    return np.round(out, DECIMALS)


def unwrap_heading(heading: np.ndarray) -> np.ndarray:
    """``phase_unwrap``: subtract 2 pi times the cumulative rounded jumps / 2 pi, so successive steps stay within
    pi."""
    adjust = np.zeros_like(heading)
    adjust[..., 1:] = np.cumsum(np.round(np.diff(heading, axis=-1) / (2 * np.pi)), axis=-1)
    return heading - 2 * np.pi * adjust


def signals_along(times_s: np.ndarray, lon: np.ndarray, lat: np.ndarray, magnitude: np.ndarray,
                  heading: np.ndarray) -> dict[str, np.ndarray]:
    """The six signals from raw accelerations (lon, lat, magnitude) and rear-axle headings [..., T] at times [T],
    along the last axis (PDM-Closed scores its proposals with these filters batched, ``pdm_comfort_metrics.py``)."""
    lon, lat, mag = smooth_acceleration(lon), smooth_acceleration(lat), smooth_acceleration(magnitude)
    heading = unwrap_heading(heading)
    return {
        "lon_acceleration": lon,
        "lat_acceleration": lat,
        "yaw_rate": derivative(heading, times_s, YAW_WINDOW, YAW_RATE_POLY, 1),
        "yaw_acceleration": derivative(heading, times_s, YAW_WINDOW, YAW_ACCEL_POLY, 2),
        "lon_jerk": derivative(lon, times_s, JERK_WINDOW, JERK_POLY, 1),
        "jerk": derivative(mag, times_s, JERK_WINDOW, JERK_POLY, 1),
    }


def within_bounds(signals: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per signal, whether every value along the last axis lies strictly inside its bounds (``_compute_within_bound``:
    min < v < max)."""
    return {name: np.all((v > BOUNDS[name][0]) & (v < BOUNDS[name][1]), axis=-1) for name, v in signals.items()}


def comfort_signals(ego: EgoTrace) -> dict[str, np.ndarray]:
    """The six signals of the comfort sub-metrics.

    Accelerations are the centre's (``center_acceleration_2d``): the devkit shifts the rear axle's by the
    displacement d = (rear_axle_to_center, 0) as a + d * yaw_rate^2 + d * yaw_acceleration, so only the
    longitudinal component changes. Lon / lat acceleration are that, smoothed (``smooth_acceleration``); lon jerk is
    the derivative of the smoothed lon acceleration (window 15, order 2); jerk is the derivative of the smoothed
    magnitude of the rear-axle acceleration (``DynamicCarState.acceleration``); yaw rate and yaw acceleration are the
    first and second derivatives of the unwrapped rear-axle heading (window 5, orders 2 and 3). Times are the
    integer microseconds / 1e6, as in the devkit.
    """
    shift = ego.rear_axle_to_center * (ego.yaw_rate**2 + ego.yaw_acceleration)
    return signals_along(ego.time_us / 1e6, ego.acceleration[:, 0] + shift, ego.acceleration[:, 1].copy(),
                         np.hypot(ego.acceleration[:, 0], ego.acceleration[:, 1]), ego.rear_axle[:, 2])


def ego_is_comfortable(ego: EgoTrace) -> ComfortResult:
    """Score 1 when every value of every signal lies strictly inside its bounds, else 0."""
    signals = comfort_signals(ego)
    within = {name: bool(v) for name, v in within_bounds(signals).items()}
    return ComfortResult(signals, within, 1.0 if all(within.values()) else 0.0)

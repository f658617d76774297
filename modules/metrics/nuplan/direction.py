"""``driving_direction_compliance``: how far the ego moves against its lane's direction within about a second.

Source: ``DrivingDirectionComplianceStatistics`` (``_extract_metric``, ``compute``) in
nuplan/planning/metrics/evaluation_metrics/common/driving_direction_compliance.py, with
``get_distance_of_closest_baseline_point_to_its_start`` (route_extractor.py); thresholds from
nuplan/planning/script/config/common/simulation_metric/high_level/driving_direction_compliance_statistics.yaml.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import Point

from modules.metrics.nuplan.routes import center_route
from modules.metrics.nuplan.trace import EgoTrace, NuplanMap

COMPLIANCE_M = 2.0  # driving_direction_compliance_threshold: up to 2 m against the lane is no violation
VIOLATION_M = 6.0  # driving_direction_violation_threshold: 6 m or more scores 0
HORIZON_S = 1.0  # time_horizon: 1 s


@dataclass(frozen=True)
class DirectionResult:
    progress: np.ndarray  # [T] per-frame movement along the current lane's baseline
    windowed: np.ndarray  # [T] the devkit's time series: progress summed over the trailing window
    min_progress_m: float  # -max negative windowed progress
    score: float


def baseline_steps(route: list[list[str]], points: np.ndarray, map_api: NuplanMap) -> np.ndarray:
    """[T] per-frame progress along the baseline of the route's first object (``_extract_metric``): 0 where the
    centre is in no lane, 0 at the frame a new lane is entered and at the frame after (the first distance is only
    stored), then the change of the distance-along-baseline of the closest baseline point. The devkit takes 0 also
    when that distance is exactly 0 (its ``and distance_to_start`` test); so do we."""
    steps = np.zeros(len(points))
    prev_id = route[0][0] if route and route[0] else None
    prev_dist: float | None = None
    for t, (xy, objs) in enumerate(zip(points, route, strict=True)):
        if not objs:
            continue
        if prev_id is not None and objs[0] == prev_id:
            dist = float(map_api.baseline(objs[0]).project(Point(float(xy[0]), float(xy[1]))))
            steps[t] = dist - prev_dist if prev_dist is not None and dist else 0.0
            prev_dist = dist
        else:
            prev_dist = None
            prev_id = objs[0]
    return steps


def driving_direction_compliance(ego: EgoTrace, map_api: NuplanMap, compliance_m: float = COMPLIANCE_M,
                                 violation_m: float = VIOLATION_M, horizon_s: float = HORIZON_S) -> DirectionResult:
    """Score 1 when the worst backward movement along the lane over the window is below 2 m, 0.5 below 6 m, else 0.

    The per-frame steps (``baseline_steps`` over ``routes.center_route`` of the centre) are summed over the
    entries ind - n .. ind with n = int(horizon_s * 1e6 / mean frame period in us): n + 1 steps, 1.1 s of motion at
    10 Hz, as the devkit's slice does. The worst backward movement is ``abs(min(windowed))``.
    """
    points = ego.center[:, :2]
    route = center_route(map_api, points)
    steps = baseline_steps(route, points, map_api)
    n = int(horizon_s * 1e6 / np.mean(np.diff(ego.time_us)))
    csum = np.concatenate([[0.0], np.cumsum(steps)])
    idx = np.arange(len(steps))
    windowed = csum[idx + 1] - csum[np.maximum(0, idx - n)]
    worst = abs(float(windowed.min()))
    score = 1.0 if worst < compliance_m else 0.5 if worst < violation_m else 0.0
    return DirectionResult(steps, windowed, 0.0 - worst, score)

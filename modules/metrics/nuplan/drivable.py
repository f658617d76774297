"""``drivable_area_compliance``: the devkit's rule that no footprint corner strays 0.3 m or more off the road.

Source: ``DrivableAreaComplianceStatistics`` (``not_in_drivable_area_with_route_object``,
``is_corner_far_from_drivable_area``, ``compute_violation_for_iteration``, ``extract_metric``, ``compute_score``) in
nuplan/planning/metrics/evaluation_metrics/common/drivable_area_compliance.py; the threshold from
nuplan/planning/script/config/common/simulation_metric/high_level/drivable_area_compliance_statistics.yaml.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modules.metrics.nuplan.routes import center_route, corners_route
from modules.metrics.nuplan.trace import EgoTrace, NuplanMap

MAX_VIOLATION_M = 0.3  # drivable_area_compliance_statistics.yaml: max_violation_threshold 0.3 m


@dataclass(frozen=True)
class DrivableResult:
    corners_in_drivable_area: np.ndarray  # [T] the devkit's per-frame time series (1.0: no corner outside)
    far_frames: np.ndarray  # [T] frames with a corner 0.3 m or more off
    score: float


def drivable_area_compliance(ego: EgoTrace, map_api: NuplanMap, max_violation_m: float = MAX_VIOLATION_M
                             ) -> DrivableResult:
    """Score 1 unless, at some frame, a footprint corner lies outside the drivable area by ``max_violation_m``
    (0.3 m) or more; then 0.

    A corner is outside when it is in no lane or lane connector (``routes.corners_route``, so lanes and connectors
    count as inside) and not in the drivable-area layer. An outside corner is far when it is at least 0.3 m from the
    lanes / connectors of the ego's centre (``routes.center_route``; skipped when the centre is in none) and at least
    0.3 m from the drivable area (a map without one: always far). Both distances must reach 0.3 m, as in
    ``is_corner_far_from_drivable_area``.
    """
    corners = ego.corners
    corner_objs = corners_route(map_api, corners)
    centre_objs = center_route(map_api, ego.center[:, :2])
    outside_area = map_api.outside_drivable_m(corners.reshape(-1, 2)).reshape(len(corners), 4)
    in_area = np.zeros((len(corners), 4), dtype=bool)
    far = np.zeros(len(corners), dtype=bool)
    for t in range(len(corners)):
        for k in range(4):
            outside = not corner_objs[t][k] and outside_area[t, k] > 0.0
            in_area[t, k] = not outside
            if not outside:
                continue
            xy = corners[t, k]
            if centre_objs[t] and min(map_api.distance_to(o, xy) for o in centre_objs[t]) < max_violation_m:
                continue
            if outside_area[t, k] >= max_violation_m:
                far[t] = True
    score = 0.0 if far.any() else 1.0
    return DrivableResult(in_area.all(axis=1).astype(np.float64), far, score)

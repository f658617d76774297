"""``speed_limit_compliance``: the devkit's overspeed integral, normalised by 2.23 m/s over the scenario.

Sources: ``SpeedLimitViolationExtractor`` (``extract_metric``, ``_get_speed_limit_violation``) and
``SpeedLimitComplianceStatistics`` (``_compute_violation_metric_score``, ``compute_score``) in
nuplan/planning/metrics/evaluation_metrics/common/speed_limit_compliance.py, with ``aggregate_metric_violations``
in nuplan/planning/metrics/evaluation_metrics/base/violation_metric_base.py; thresholds from
nuplan/planning/script/config/common/simulation_metric/high_level/speed_limit_compliance_statistics.yaml.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modules.metrics.nuplan.routes import center_route
from modules.metrics.nuplan.trace import EgoTrace, NuplanMap

MAX_OVERSPEED_MPS = 2.23  # max_overspeed_value_threshold (5 mph); the yaml's max_violation_threshold is unused here
MIN_OVERSPEED_MPS = 1e-3  # _compute_violation_metric_score's floor on that threshold


@dataclass(frozen=True)
class SpeedLimitResult:
    overspeed: np.ndarray  # [T] m/s above the limit (0 where compliant or no limit is known)
    score: float


def lane_speed_limit(map_api: NuplanMap, objs: list[str]) -> float | None:
    """The limit ``_get_speed_limit_violation`` compares with: a lane's own limit; in lane connectors, the largest
    limit of every connector's successor and predecessor lanes (not the connector's own). None when any of those
    limits is missing or 0 (the devkit's ``all(speed_limits)``) or, for connectors, when there are no neighbours."""
    if not objs:
        return None
    if not map_api.is_connector(objs[0]):
        limits = [map_api.speed_limit(objs[0])]
    else:
        limits = [map_api.speed_limit(n) for o in objs for n in (*map_api.outgoing(o), *map_api.incoming(o))]
    if not limits or not all(limits):
        return None
    return float(max(limits))


def overspeed(ego: EgoTrace, map_api: NuplanMap) -> np.ndarray:
    """[T] the ego's speed (rear-axle speed magnitude) minus the limit of its centre's route objects
    (``routes.center_route``), where positive; 0 off the lanes and where the limit is unknown."""
    route = center_route(map_api, ego.center[:, :2])
    limits = np.array([np.nan if (lim := lane_speed_limit(map_api, objs)) is None else lim for objs in route])
    over = ego.speed - limits
    return np.where(np.isfinite(over) & (over > 0), over, 0.0)


def speed_limit_compliance(ego: EgoTrace, map_api: NuplanMap, max_overspeed_mps: float = MAX_OVERSPEED_MPS
                           ) -> SpeedLimitResult:
    """Score 1 without overspeed; else max(0, 1 - sum(overspeed) * dt / (2.23 m/s * duration)), dt the mean frame
    period and duration the last minus the first time (``_compute_violation_metric_score``); a scenario of zero
    duration scores 1."""
    over = overspeed(ego, map_api)
    if not (over > 0).any():
        return SpeedLimitResult(over, 1.0)
    us = ego.time_us
    dt = float(np.mean(np.diff(us))) * 1e-6
    duration = (us[-1] - us[0]) * 1e-6
    if duration <= 0:
        return SpeedLimitResult(over, 1.0)
    loss = float(np.sum(over)) * dt / (max(max_overspeed_mps, MIN_OVERSPEED_MPS) * duration)
    return SpeedLimitResult(over, float(max(0.0, 1.0 - loss)))

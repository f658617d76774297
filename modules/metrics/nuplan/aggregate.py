"""The closed-loop score (CLS): per scenario, the product of the multiplier metrics times the weighted average of the
others; over scenarios, their mean.

Sources: ``WeightedAverageMetricAggregator._compute_scenario_score``, ``_group_scenario_type_metric`` and
``_group_final_score_metric`` in nuplan/planning/metrics/aggregator/weighted_average_metric_aggregator.py; weights and
multipliers from nuplan/planning/script/config/simulation/metric_aggregator/
closed_loop_nonreactive_agents_weighted_average.yaml (CLS-NR) and closed_loop_reactive_agents_weighted_average.yaml
(CLS-R), which agree; the metric set from nuplan/planning/script/config/common/simulation_metric/
simulation_closed_loop_{nonreactive,reactive}_agents.yaml.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from modules.metrics.nuplan.collisions import at_fault_collisions
from modules.metrics.nuplan.comfort import ego_is_comfortable
from modules.metrics.nuplan.direction import driving_direction_compliance
from modules.metrics.nuplan.drivable import drivable_area_compliance
from modules.metrics.nuplan.progress import ego_is_making_progress, ego_progress_along_expert_route
from modules.metrics.nuplan.routes import in_common_or_connected
from modules.metrics.nuplan.speed_limit import speed_limit_compliance
from modules.metrics.nuplan.trace import EgoTrace, NuplanMap, ObjectTrace, check_aligned
from modules.metrics.nuplan.ttc import time_to_collision

MULTIPLIERS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
               "driving_direction_compliance")  # multiple_metrics
WEIGHTS = {"ego_progress_along_expert_route": 5.0, "time_to_collision_within_bound": 5.0,
           "speed_limit_compliance": 4.0, "ego_is_comfortable": 2.0}  # metric_weights
DEFAULT_WEIGHT = 1.0  # metric_weights.default, for any other scored metric


def scenario_score(metrics: Mapping[str, float | None]) -> float:
    """``_compute_scenario_score``: multiply the multiplier metrics, average the others with their weights (1.0 for a
    name not in ``WEIGHTS``), skip None values, and return product * weighted average (0 when nothing is averaged).
    With the CLS metrics that is (multipliers) * (5 progress + 5 TTC + 4 speed limit + 2 comfort) / 16."""
    product, total, weights = 1.0, 0.0, 0.0
    for name, value in metrics.items():
        if value is None:
            continue
        if not np.isfinite(value):
            raise ValueError(f"metric {name} is not finite: {value}")
        if name in MULTIPLIERS:
            product *= float(value)
        else:
            w = WEIGHTS.get(name, DEFAULT_WEIGHT)
            total += w * float(value)
            weights += w
    return product * (total / weights if weights else 0.0)


def mean_score(scores: Sequence[float]) -> float:
    """The final score: the devkit averages per scenario type and then weights each type's mean by its scenario count,
    which is the plain mean over scenarios."""
    if len(scores) == 0:
        raise ValueError("no scenarios to average")
    return float(np.mean(scores))


def scenario_metrics(ego: EgoTrace, objects: ObjectTrace, expert: EgoTrace, map_api: NuplanMap) -> dict[str, float]:
    """Every CLS sub-metric of one scenario (the scored metrics of the CLS metric config, under their devkit names),
    plus a few statistics a report may show, and ``score`` (``scenario_score`` of the eight scores)."""
    check_aligned(ego, objects)
    one_lane = in_common_or_connected(map_api, ego)
    collisions = at_fault_collisions(ego, objects, map_api, in_one_lane=one_lane)
    ttc = time_to_collision(ego, objects, map_api, collisions, one_lane)
    progress = ego_progress_along_expert_route(ego, expert, map_api)
    direction = driving_direction_compliance(ego, map_api)
    scores = {
        "no_ego_at_fault_collisions": collisions.score,
        "drivable_area_compliance": drivable_area_compliance(ego, map_api).score,
        "ego_is_making_progress": ego_is_making_progress(progress.ratio),
        "driving_direction_compliance": direction.score,
        "ego_progress_along_expert_route": progress.ratio,
        "time_to_collision_within_bound": ttc.score,
        "speed_limit_compliance": speed_limit_compliance(ego, map_api).score,
        "ego_is_comfortable": ego_is_comfortable(ego).score,
    }
    out = dict(scores)
    out.update({
        "number_of_at_fault_collisions": float(collisions.num_at_fault),
        "min_time_to_collision": ttc.min_ttc,
        "ego_progress_m": progress.ego_progress_m,
        "expert_progress_m": progress.expert_progress_m,
        "min_progress_along_driving_direction_m": direction.min_progress_m,
        "score": scenario_score(scores),
    })
    return out

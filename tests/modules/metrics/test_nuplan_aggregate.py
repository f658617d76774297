"""The CLS aggregate against a direct transcription of the devkit's weighted formula
(aggregator/weighted_average_metric_aggregator.py with closed_loop_*_weighted_average.yaml), and the per-scenario
metrics on whole hand-built scenarios."""

from __future__ import annotations

import numpy as np
import pytest
from nuplan_scenes import ego_trace, lane, objects

from modules.metrics.nuplan.aggregate import mean_score, scenario_metrics, scenario_score
from modules.metrics.nuplan.trace import ObjectTrace, ShapelyMap


def _formula(collisions, drivable, making, direction, progress, ttc, speed, comfort):
    # (multipliers) * (5 progress + 5 TTC + 4 speed limit + 2 comfort) / 16
    return collisions * drivable * making * direction * (5 * progress + 5 * ttc + 4 * speed + 2 * comfort) / 16


def _metrics(collisions, drivable, making, direction, progress, ttc, speed, comfort):
    return {"no_ego_at_fault_collisions": collisions, "drivable_area_compliance": drivable,
            "ego_is_making_progress": making, "driving_direction_compliance": direction,
            "ego_progress_along_expert_route": progress, "time_to_collision_within_bound": ttc,
            "speed_limit_compliance": speed, "ego_is_comfortable": comfort}


@pytest.mark.parametrize("values", [
    (1, 1, 1, 1, 1, 1, 1, 1),
    (1, 1, 1, 1, 0.8, 0, 0.9, 1),  # (4 + 0 + 3.6 + 2) / 16 = 0.6
    (0.5, 1, 1, 0.5, 0.75, 1, 0.3, 0),  # 0.25 * (3.75 + 5 + 1.2) / 16
    (1, 1, 1, 1, 0.0, 0.0, 0.0, 1.0),  # 2 / 16
])
def test_weighted_formula(values):
    assert scenario_score(_metrics(*values)) == pytest.approx(_formula(*values))


def test_hand_values():
    assert scenario_score(_metrics(1, 1, 1, 1, 0.8, 0, 0.9, 1)) == pytest.approx(0.6)
    assert scenario_score(_metrics(1, 1, 1, 1, 0.0, 0.0, 0.0, 1.0)) == pytest.approx(0.125)


@pytest.mark.parametrize("zeroed", ["no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
                                    "driving_direction_compliance"])
def test_a_zero_multiplier_zeroes_the_score(zeroed):
    m = _metrics(1, 1, 1, 1, 1, 1, 1, 1)
    m[zeroed] = 0.0
    assert scenario_score(m) == 0.0


def test_none_is_skipped_and_other_metrics_weigh_one():
    # _compute_scenario_score skips None; a scored metric outside metric_weights gets the default weight 1.
    m = _metrics(1, 1, 1, 1, 1, 0, 1, 1)
    m["speed_limit_compliance"] = None
    assert scenario_score(m) == pytest.approx((5 + 0 + 2) / 12)
    m["some_other_metric"] = 0.0
    assert scenario_score(m) == pytest.approx((5 + 0 + 2 + 0) / 13)


def test_mean_over_scenarios():
    # Per scenario type means weighted by their counts = the plain mean: types {a: [1, 0.5], b: [0]} -> 1.5 / 3.
    type_means = {"a": (0.75, 2), "b": (0.0, 1)}
    by_type = sum(mean * n for mean, n in type_means.values()) / 3
    assert mean_score([1.0, 0.5, 0.0]) == pytest.approx(by_type) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        mean_score([])


MAP = ShapelyMap([lane("A", 0, 200, -2, 2, speed_limit=15.0)])


def test_clean_scenario_scores_one():
    # Ego = expert, 10 m/s straight down a 15 m/s lane, nobody around: every metric 1, score 1.
    x = 10 + np.arange(40)
    ego = ego_trace(x)
    res = scenario_metrics(ego, ObjectTrace.empty(40), ego_trace(x), MAP)
    assert res["score"] == 1.0
    assert all(res[k] == 1.0 for k in ("no_ego_at_fault_collisions", "drivable_area_compliance",
                                       "ego_is_making_progress", "driving_direction_compliance",
                                       "ego_progress_along_expert_route", "time_to_collision_within_bound",
                                       "speed_limit_compliance", "ego_is_comfortable"))


def test_scenario_with_slow_ego_and_speeding():
    # Expert 20 m/s (5 m/s over: speed metric low but that is the expert's), ego 5 m/s: progress 1/4 = 0.25 >= 0.2
    # (making progress 1); nothing else wrong: score (5 * 0.25 + 5 + 4 + 2) / 16.
    n = 40
    ego = ego_trace(10 + 0.5 * np.arange(n))
    expert = ego_trace(10 + 2.0 * np.arange(n))
    res = scenario_metrics(ego, ObjectTrace.empty(n), expert, MAP)
    assert res["ego_progress_along_expert_route"] == pytest.approx(0.25)
    assert res["score"] == pytest.approx((5 * 0.25 + 11) / 16)


def test_at_fault_collision_zeroes_the_scenario():
    # The ego drives into a stopped car: at-fault (stopped track), vehicle: multiplier 0.
    n = 40
    x = 10 + np.arange(n)
    car = np.tile([30.0, 0.0, 0.0, 4.0, 2.0], (n, 1))
    res = scenario_metrics(ego_trace(x), objects([{"boxes": car, "category": "vehicle", "id": "c"}]), ego_trace(x), MAP)
    assert res["no_ego_at_fault_collisions"] == 0.0 and res["score"] == 0.0
    assert res["time_to_collision_within_bound"] == 0.0


def test_non_finite_metric_raises():
    with pytest.raises(ValueError, match="not finite"):
        scenario_score(_metrics(1, 1, 1, 1, np.nan, 1, 1, 1))

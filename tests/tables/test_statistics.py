"""Scene-level statistics against independent computations: Wilson intervals against the formula written out and
scipy's binomtest, bootstrap intervals where the answer is known, exact McNemar against binomial sums written out
with math.comb, the Wilcoxon p-value against a full enumeration of sign flips."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.stats import binomtest

from pipelines.statistics import (
    bootstrap_interval,
    exact_mcnemar,
    paired_bootstrap,
    t_interval,
    wilcoxon_p,
    wilson_interval,
)

COUNTS = [(0, 1), (0, 10), (1, 10), (5, 10), (6, 10), (10, 10), (3, 7), (17, 500), (250, 500), (499, 500)]


def wilson_by_hand(k: int, n: int, z: float) -> tuple[float, float]:
    """Wilson (1927): (p + z^2/2n -/+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), in percent."""
    p = k / n
    centre = p + z**2 / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    return 100 * (centre - half) / (1 + z**2 / n), 100 * (centre + half) / (1 + z**2 / n)


@pytest.mark.parametrize("k, n", COUNTS)
def test_wilson_interval_is_the_formula_and_scipys(k, n):
    lo, hi = wilson_interval(k, n)
    assert (lo, hi) == pytest.approx(wilson_by_hand(k, n, 1.959963984540054), abs=1e-9)
    reference = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert (lo, hi) == pytest.approx((100 * reference.low, 100 * reference.high), abs=1e-9)
    assert 0.0 <= lo <= 100 * k / n <= hi <= 100.0


def test_wilson_interval_at_other_confidence_and_the_issues_figures():
    reference = binomtest(3, 7).proportion_ci(confidence_level=0.9, method="wilson")
    assert wilson_interval(3, 7, 0.9) == pytest.approx((100 * reference.low, 100 * reference.high), abs=1e-9)
    assert wilson_interval(6, 10) == pytest.approx((31.3, 83.2), abs=0.05)  # issue 21: "from 31 % to 83 %"
    assert wilson_interval(5, 10) == pytest.approx((23.7, 76.3), abs=0.05)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_bootstrap_of_constant_values_has_zero_width():
    assert bootstrap_interval(np.full(37, 2.5)) == (2.5, 2.5)


def test_bootstrap_of_a_large_normal_sample_is_the_normal_interval():
    values = np.random.default_rng(7).normal(3.0, 2.0, size=4000)
    half = 1.959964 * values.std(ddof=1) / math.sqrt(len(values))
    lo, hi = bootstrap_interval(values)
    assert lo == pytest.approx(values.mean() - half, abs=0.05 * half)
    assert hi == pytest.approx(values.mean() + half, abs=0.05 * half)


def test_bootstrap_drops_nans_is_seeded_and_empty_is_nan():
    values = np.random.default_rng(1).exponential(size=50)
    with_nans = np.concatenate([values[:20], [np.nan], values[20:], [np.nan]])
    assert bootstrap_interval(with_nans) == bootstrap_interval(values)  # same values, same seeded draws
    assert bootstrap_interval(values, seed=3) == bootstrap_interval(values, seed=3)
    assert bootstrap_interval(values, seed=3) != bootstrap_interval(values, seed=4)
    assert all(math.isnan(v) for v in bootstrap_interval([np.nan]))


def mcnemar_by_hand(b: int, c: int) -> float:
    """Two-sided exact: twice the Binomial(b + c, 1/2) tail at min(b, c), capped at 1."""
    n = b + c
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2**n
    return min(1.0, 2 * tail)


@pytest.mark.parametrize("b, c", [(1, 0), (6, 0), (0, 6), (5, 0), (2, 3), (2, 1), (10, 2), (30, 12), (40, 41)])
def test_exact_mcnemar_is_the_binomial_sum(b, c):
    assert exact_mcnemar(b, c) == pytest.approx(mcnemar_by_hand(b, c), rel=1e-12)


def test_exact_mcnemar_thresholds():
    assert exact_mcnemar(6, 0) == 0.03125  # six discordant scenes all one way: the fewest that reach p < 0.05
    assert exact_mcnemar(5, 0) == 0.0625
    assert exact_mcnemar(0, 0) == 1.0


def test_paired_bootstrap_of_equal_runs_separates_nothing():
    assert paired_bootstrap(np.zeros(12)) == (0.0, 0.0, 0.0, 1.0)


def test_paired_bootstrap_mean_interval_and_p():
    rng = np.random.default_rng(2)
    shifted = rng.normal(0.5, 1.0, size=400)
    mean, lo, hi, p = paired_bootstrap(shifted)
    assert mean == pytest.approx(shifted.mean(), rel=1e-12) and lo < mean < hi and lo > 0
    assert p == pytest.approx(2 / 10_001)  # no resampled mean at or below 0: the +1 correction's floor
    centred = shifted - shifted.mean()
    _, lo, hi, p = paired_bootstrap(centred)
    assert lo < 0 < hi and p > 0.5
    for diffs in (rng.normal(0.1, 1.0, size=60), rng.normal(0.3, 1.0, size=60), rng.normal(-0.4, 1.0, size=30)):
        _, lo, hi, p = paired_bootstrap(diffs)
        assert (p < 0.05) == (lo > 0 or hi < 0)  # the p-value inverts the percentile interval


def wilcoxon_by_enumeration(diffs: np.ndarray) -> float:
    """Exact two-sided signed-rank p-value: the share of the 2^n sign patterns whose W+ is as extreme."""
    ranks = np.argsort(np.argsort(np.abs(diffs))) + 1.0  # no ties in the test data
    observed = ranks[diffs > 0].sum()
    total = ranks.sum()
    statistics = np.array([ranks[list(signs)].sum() for signs in itertools.product([False, True], repeat=len(ranks))])
    extreme = min(observed, total - observed)
    return min(1.0, 2 * float(np.mean(statistics <= extreme)))


@pytest.mark.parametrize("diffs", [[1.5, -0.2, 2.0, 0.7, 3.1, -0.4, 1.1, 0.9], [0.3, -1.2, 0.5, -0.8, 0.1, 1.4, -2.6],
                                   [4.0, 3.0, 2.5, 1.0, 0.5, 6.0]])
def test_wilcoxon_p_is_the_exact_signed_rank_test(diffs):
    assert wilcoxon_p(diffs) == pytest.approx(wilcoxon_by_enumeration(np.array(diffs)), rel=1e-9)


def test_wilcoxon_p_without_a_difference_is_one():
    assert wilcoxon_p([0.0, 0.0, 0.0]) == 1.0
    assert wilcoxon_p([np.nan]) == 1.0
    assert wilcoxon_p([1.0, 2.0, 0.0, np.nan, 3.0]) == wilcoxon_p([1.0, 2.0, 3.0])  # zeros and NaNs dropped


def test_t_interval_is_the_textbook_interval_and_test():
    # 10 values 1..10: mean 5.5, sd sqrt(55/6) = 3.0277, t(0.975, 9) = 2.2622 from the table: half width 2.1659
    mean, lo, hi, p = t_interval(np.arange(1.0, 11.0))
    assert mean == 5.5
    assert (lo, hi) == pytest.approx((5.5 - 2.1659, 5.5 + 2.1659), abs=1e-3)
    # t = 5.5 / (3.0277 / sqrt 10) = 5.7446 on 9 d.o.f.: two-sided p = 2.78e-4 (t table / scipy's ttest_1samp)
    assert p == pytest.approx(2.78e-4, rel=1e-2)
    assert t_interval([1.0, -1.0, 1.0, -1.0])[3] == pytest.approx(1.0)
    assert t_interval([2.0])[1:] == (pytest.approx(float("nan"), nan_ok=True),) * 2 + (1.0,)

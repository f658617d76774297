"""Scene-level uncertainty and paired tests for closed-loop results.

A closed-loop rate is a count of failed scenes out of a few hundred at best (ten on the quick splits), and two
planners evaluated on the same scenes fail on largely the same ones, so a difference between two rates means
little without an interval and a paired test. These functions give both: Wilson intervals for rates, percentile
bootstrap intervals for per-scene means, and paired tests (exact McNemar for 0/1 outcomes, paired bootstrap and
Wilcoxon signed-rank for continuous ones). Intervals are in the values' own units; Wilson's in percent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats

RESAMPLES = 10_000
_CHUNK_VALUES = 4_000_000  # resampled values drawn at a time, so 500 scenes x 3 seeds x 10,000 fit in memory


def _two_sided_z(confidence: float) -> float:
    return float(stats.norm.ppf(0.5 + confidence / 2))


def wilson_interval(failed: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of the rate ``failed / n``, in percent. Unlike the normal approximation it stays
    inside 0-100 and keeps its coverage at 0/n and n/n, which small splits hit often. n = 0 gives (nan, nan)."""
    if n == 0:
        return math.nan, math.nan
    z = _two_sided_z(confidence)
    p = failed / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    lo = 0.0 if failed == 0 else centre - half  # exact at the ends, where rounding would leave 1e-15 off
    hi = 1.0 if failed == n else centre + half
    return 100 * lo, 100 * hi


def _finite(values: Sequence[float] | np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    return values[~np.isnan(values)]


def _bootstrap_means(values: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    """Means of ``resamples`` resamples with replacement of ``values``, from a seeded generator so a report
    comes out the same every time it is written."""
    rng = np.random.default_rng(seed)
    per_chunk = max(1, _CHUNK_VALUES // len(values))
    means = [values[rng.integers(0, len(values), size=(min(per_chunk, resamples - done), len(values)))].mean(axis=1)
             for done in range(0, resamples, per_chunk)]
    return np.concatenate(means)


def _percentiles(means: np.ndarray, confidence: float) -> tuple[float, float]:
    lo, hi = np.percentile(means, [50 * (1 - confidence), 50 * (1 + confidence)])
    return float(lo), float(hi)


def bootstrap_interval(values: Sequence[float] | np.ndarray, confidence: float = 0.95, resamples: int = RESAMPLES,
                       seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of per-scene values (NaNs, scenes without a value, dropped):
    resampling scenes rather than frames keeps the frames of one scene, which are correlated, together.
    No values give (nan, nan)."""
    values = _finite(values)
    if len(values) == 0:
        return math.nan, math.nan
    return _percentiles(_bootstrap_means(values, resamples, seed), confidence)


def exact_mcnemar(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value of paired 0/1 outcomes: ``b`` pairs fail in the first run only, ``c`` in
    the second only. Under the null each discordant pair goes either way with probability 1/2, so the p-value is
    a binomial tail; the chi-square version is wrong for the handful of discordant scenes a split gives."""
    if b + c == 0:
        return 1.0
    return min(1.0, 2 * float(stats.binom.cdf(min(b, c), b + c, 0.5)))


def paired_bootstrap(diffs: Sequence[float] | np.ndarray, confidence: float = 0.95, resamples: int = RESAMPLES,
                     seed: int = 0) -> tuple[float, float, float, float]:
    """(mean, lo, hi, p) of paired differences (NaNs dropped): the mean, its percentile bootstrap interval and a
    two-sided bootstrap p-value: twice the share of resampled means at or beyond 0 on the side away from the mean,
    with the +1 Monte Carlo correction ((k + 1) / (resamples + 1)) so it is never 0, capped at 1. It is the
    smallest 1 - confidence whose percentile interval still holds 0, so p < 0.05 exactly when the 95 % interval
    excludes 0 (up to that correction). No differences give (nan, nan, nan, 1.0)."""
    diffs = _finite(diffs)
    if len(diffs) == 0:
        return math.nan, math.nan, math.nan, 1.0
    means = _bootstrap_means(diffs, resamples, seed)
    lo, hi = _percentiles(means, confidence)
    other_side = min(int((means <= 0).sum()), int((means >= 0).sum()))
    p = min(1.0, 2 * (other_side + 1) / (resamples + 1))
    return float(diffs.mean()), lo, hi, p


def wilcoxon_p(diffs: Sequence[float] | np.ndarray) -> float:
    """Two-sided Wilcoxon signed-rank p-value of paired differences (NaNs dropped, zero differences dropped as
    Wilcoxon's own rule): a rank test, so one scene with a huge difference cannot decide it alone. No non-zero
    difference gives 1.0 (nothing separates the runs)."""
    diffs = _finite(diffs)
    if not np.any(diffs != 0):
        return 1.0
    return float(stats.wilcoxon(diffs, zero_method="wilcox").pvalue)


def t_interval(values: Sequence[float] | np.ndarray, confidence: float = 0.95) -> tuple[float, float, float, float]:
    """(mean, lo, hi, p) of a few independent values (NaNs dropped): the mean, its Student-t interval and the
    two-sided one-sample t-test p-value against 0. For differences paired by training seed, where each seed is
    one independent run (the ring road's 100 rollouts of a seed are one path rotated); fewer than two values
    give (mean, nan, nan, 1.0)."""
    values = _finite(values)
    if len(values) < 2:
        return (float(values.mean()) if len(values) else math.nan), math.nan, math.nan, 1.0
    mean, sem = float(values.mean()), float(values.std(ddof=1) / math.sqrt(len(values)))
    half = float(stats.t.ppf(0.5 + confidence / 2, len(values) - 1)) * sem
    p = 1.0 if sem == 0 and mean == 0 else 0.0 if sem == 0 else float(2 * stats.t.sf(abs(mean) / sem, len(values) - 1))
    return mean, mean - half, mean + half, p

"""The tables' paired verdicts: is a row better than, worse than, or not separated from a reference row (Table 1:
constant velocity, PhysVarMix; Table 2: the full model, "Ours") on each metric, at p < 0.05 on the same scenes?

A row has one run per training seed, each scored on the same scenes as the reference. Pooling the seeds' rows
would count every scene three times and overstate the evidence, so each scene's value is first averaged over the
row's runs (a rate becomes the share of seeds that failed the scene), and the test is paired over scenes: for the
rates an exact two-sided sign test on the scenes where the two rows differ (with one seed a side it is exactly
McNemar's test), for L2, discomfort and nuPlan's score Wilcoxon's signed-rank test on the per-scene differences.
Lower is better, but for nuPlan's score (CLS-NR or CLS-R, whichever the runs were scored with; nuPlan rows only).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from pipelines.closed_loop.report import HIGHER_IS_BETTER, MEAN_COLUMNS, NUPLAN_SCORE, distinct_seed_rows
from pipelines.statistics import exact_mcnemar, wilcoxon_p

ALPHA = 0.05
# Table 1's metrics (report key) and their per_scene.csv columns.
COLUMNS = {"collision_pct": "collision", "offroad_pct": "offroad", "discomfort_pct": "discomfort", "l2_m": "l2",
           "cls": NUPLAN_SCORE}


def scene_means(runs_rows: Sequence[pd.DataFrame]) -> pd.DataFrame:
    """Per scene id, each metric's mean over the runs (each run's seeds reduced as its report's)."""
    rows = pd.concat([distinct_seed_rows(r).groupby("scene_id")[[c for c in COLUMNS.values() if c in r]].mean()
                      for r in runs_rows])
    return rows.groupby(level=0).mean()


def paired_p(a: np.ndarray, b: np.ndarray, column: str) -> float:
    """Two-sided p of the paired per-scene values ``a`` and ``b``: a sign test for rates, Wilcoxon for means and
    scores."""
    diffs = a - b
    if column in MEAN_COLUMNS or column in HIGHER_IS_BETTER:
        return wilcoxon_p(diffs)
    return exact_mcnemar(int((diffs > 0).sum()), int((diffs < 0).sum()))


def verdict(row_runs: Sequence[pd.DataFrame | None], reference_runs: Sequence[pd.DataFrame | None]) -> dict:
    """metric -> (verdict, p, scenes) of the row against the reference; ``None`` where a side has no per-scene rows
    or the two were scored on different scenes (no pairing, no verdict)."""
    if not row_runs or not reference_runs or any(r is None for r in [*row_runs, *reference_runs]):
        return dict.fromkeys(COLUMNS)
    a, b = scene_means(row_runs), scene_means(reference_runs)
    if set(a.index) != set(b.index):
        return dict.fromkeys(COLUMNS)
    b = b.loc[a.index]
    out = {}
    for metric, column in COLUMNS.items():
        if column not in a or column not in b:
            out[metric] = None
            continue
        keep = a[column].notna() & b[column].notna()
        x, y = a[column][keep].to_numpy(float), b[column][keep].to_numpy(float)
        p = paired_p(x, y, column)
        lower = x.mean() < y.mean()
        word = "not separated" if p >= ALPHA else "better" if lower != (column in HIGHER_IS_BETTER) else "worse"
        out[metric] = (word, p, int(keep.sum()))
    return out


def verdict_text(value: tuple[str, float, int] | None) -> str:
    """``better (p 0.003)``, ``not separated (p 0.41)``, or ``--``."""
    if value is None:
        return "--"
    word, p, _ = value
    return f"{word} (p {p:.3f})" if p >= 0.001 else f"{word} (p < 0.001)"


def verdict_lines(judged: Sequence[tuple[Sequence[str], str, dict]], key_titles: Sequence[str],
                  metrics: Sequence[tuple[str, str]], means: str, better: str = "lower") -> list[str]:
    """Markdown: one line per (row's key cells, reference's name, its verdicts), with the scene count, under a
    sentence saying how they were tested (``means``: the metrics Wilcoxon tests; ``better``: which way is better)."""
    if not judged:
        return []
    lines = ["", "Paired verdicts (each scene averaged over the row's seeds, then a sign test for the rates, Wilcoxon "
             f"for {means}, p < 0.05; better: {better}; `--`: no per-scene rows, other scenes, or no such metric):", "",
             "| " + " | ".join(key_titles) + " | against | N | " + " | ".join(name for _, name in metrics) + " |",
             "|" + "---|" * (len(key_titles) + len(metrics) + 2)]
    for keys, name, v in judged:
        n = next((x[2] for x in v.values() if x is not None), "--")
        lines.append("| " + " | ".join(keys) + f" | {name} | {n} | "
                     + " | ".join(verdict_text(v[m]) for m, _ in metrics) + " |")
    return lines

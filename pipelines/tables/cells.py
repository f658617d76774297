"""What the paper's tables share: the closed-loop metrics they report, the evaluation reports they are built from,
and their cells in Markdown and LaTeX: mean +/- std over training seeds and, beside it, the interval over the
scenes of all the row's runs pooled (each run's per_scene.csv)."""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from pipelines.closed_loop.report import distinct_seed_rows, pooled_intervals

# The closed-loop columns of Tables 1 and 2: (report.json key, column title).
METRICS = (("collision_pct", "Collision (%)"), ("offroad_pct", "Off-road (%)"),
           ("discomfort_pct", "Discomfort (%)"), ("l2_m", "L2 (m)"))

Cell = tuple[float, float] | None  # (mean, population std) over runs, None without runs
# Over the pooled scenes: (failed scenes or None for a mean, scenes, per-scene mean, (lo, hi)); None without rows.
SceneCell = tuple[int | None, int, float | None, tuple[float | None, float | None]] | None
_CAPTION = ("Cells: mean ± std (population) over training seeds; in brackets, over the scenes of every seed's run "
            "pooled (their per_scene.csv): failed scenes / scenes and the Wilson 95 % interval for the rates, the "
            "mean of the per-scene values and its bootstrap 95 % interval for discomfort and L2 (the cell's mean "
            "pools frames). Rows whose runs lack per_scene.csv have no brackets.")


def read_report(path: Path) -> dict:
    """An evaluate.py ``report.json`` with ``report_dir`` (its folder, where its per-scene rows are) added."""
    return {**json.loads(path.read_text()), "report_dir": str(path.parent)}


def reports(runs_dir: Path) -> Iterator[dict]:
    """Every closed-loop ``report.json`` under ``runs_dir`` (``read_report``), in path order."""
    for path in sorted(Path(runs_dir).rglob("report.json")):
        report = read_report(path)
        if report.get("mode", "closed_loop") == "closed_loop":
            yield report


def scene_rows(report: dict, reference: str | None = None) -> pd.DataFrame | None:
    """The per-scene rows of a report's run, or of the reference policy ``reference`` evaluated beside it; None
    where the file is missing (reports written before scene-level intervals)."""
    folder = Path(report["report_dir"])
    path = folder / ("per_scene.csv" if reference is None else "per_scene_references.csv")
    if not path.is_file():
        return None
    rows = pd.read_csv(path)
    return rows if reference is None else rows[rows["policy"] == reference].drop(columns="policy")


def metric_cells(runs: Sequence[dict]) -> dict[str, Cell]:
    """Mean and population std of each metric over the runs (their reports, or their reference entries)."""
    cells = {}
    for metric, _ in METRICS:
        values = np.array([r[metric] for r in runs], dtype=float)
        cells[metric] = (float(values.mean()), float(values.std(ddof=0))) if len(values) else None
    return cells


def scene_cells(runs_rows: Sequence[pd.DataFrame | None]) -> dict[str, SceneCell]:
    """Each metric's counts and interval over the scenes of the runs pooled (each run's seeds reduced as its
    report's); all None without runs or when a run has no rows, so no row pools a part of its runs."""
    if not runs_rows or any(rows is None for rows in runs_rows):
        return {metric: None for metric, _ in METRICS}
    pooled = pooled_intervals(pd.concat([distinct_seed_rows(rows) for rows in runs_rows], ignore_index=True))
    return {metric: (pooled.get(f"{metric}_failed"), pooled[f"{metric}_scenes"], pooled.get(f"{metric}_scene_mean"),
                     tuple(pooled[f"{metric}_ci"])) if f"{metric}_ci" in pooled else None for metric, _ in METRICS}


def _number(value: float | None, digits: int) -> str:
    return "--" if value is None else f"{value:.{digits}f}"


def cell(value: Cell, latex: bool, scenes: SceneCell = None) -> str:
    """``mean ± std`` and, with ``scenes``, ``(failed/N, lo-hi)`` for a rate or ``(scene mean, lo-hi)``."""
    if value is None:
        return "--"
    pm = r"\,$\pm$\," if latex else " ± "
    text = f"{value[0]:.2f}{pm}{value[1]:.2f}"
    if scenes is None:
        return text
    failed, n, mean, (lo, hi) = scenes
    dash = "--" if latex else "-"
    digits = 1 if failed is not None else 2
    head = f"{failed}/{n}" if failed is not None else _number(mean, 2)
    return f"{text} ({head}, {_number(lo, digits)}{dash}{_number(hi, digits)})"


def caption(rows: Sequence[dict], latex: bool) -> list[str]:
    """The lines under a table (a comment above a LaTeX one) that say what ± and the brackets are, where some
    row has brackets."""
    if not any(scenes is not None for r in rows for scenes in r["scenes"].values()):
        return []
    return [f"% {_CAPTION}"] if latex else ["", _CAPTION]


def latex_text(text: str) -> str:
    """Plain text as LaTeX (the characters our labels use)."""
    return text.replace("%", r"\%").replace("#", r"\#").replace("_", r"\_")

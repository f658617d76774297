"""What the paper's tables share: the closed-loop metrics they report, the evaluation reports they are built from,
and mean +/- std cells in Markdown and LaTeX."""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

# The closed-loop columns of Tables 1 and 2: (report.json key, column title).
METRICS = (("collision_pct", "Collision (%)"), ("offroad_pct", "Off-road (%)"),
           ("discomfort_pct", "Discomfort (%)"), ("l2_m", "L2 (m)"))

Cell = tuple[float, float] | None  # (mean, population std) over runs, None without runs


def reports(runs_dir: Path) -> Iterator[dict]:
    """Every closed-loop ``report.json`` under ``runs_dir`` (evaluate.py's), in path order."""
    for path in sorted(Path(runs_dir).rglob("report.json")):
        report = json.loads(path.read_text())
        if report.get("mode", "closed_loop") == "closed_loop":
            yield report


def metric_cells(runs: Sequence[dict]) -> dict[str, Cell]:
    """Mean and population std of each metric over the runs (their reports, or their reference entries)."""
    cells = {}
    for metric, _ in METRICS:
        values = np.array([r[metric] for r in runs], dtype=float)
        cells[metric] = (float(values.mean()), float(values.std(ddof=0))) if len(values) else None
    return cells


def cell(value: Cell, latex: bool) -> str:
    if value is None:
        return "--"
    pm = r"\,$\pm$\," if latex else " ± "
    return f"{value[0]:.2f}{pm}{value[1]:.2f}"


def latex_text(text: str) -> str:
    """Plain text as LaTeX (the characters our labels use)."""
    return text.replace("%", r"\%").replace("#", r"\#").replace("_", r"\_")

"""``python -m pipelines.tools.tables RUNS_DIR``: aggregate finished ablation runs into the paper's Table 2.

Every ``report.json`` under the folder (written by evaluate.py: ``collision_pct``, ``offroad_pct``,
``discomfort_pct``, ``l2_m``, and ``ablation_row``, copied from the evaluated checkpoint's training config) is
one run of its Table 2 row; reports of checkpoints outside the ablations have no row and are ignored. Rows come
out in the paper's order with mean +/- std over the runs (seeds) of each row, as Markdown and LaTeX; rows
without finished runs are listed as missing rather than silently dropped.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pipelines.atomic import write_text_atomic
from pipelines.tools.table2_figure import plot_table2

# Table 2 of the paper, in its order: (row key, label, Data.Std column, Ego column).
ROWS = (
    ("explicit_ego_features", "Explicit ego features", "--", True),
    ("ego_dropout", "Ego dropout", "--", True),
    ("ego_coordinate_only", "Ego coordinate only", "--", True),
    ("std_0", "No augmentation (std=0)", "0", False),
    ("std_1", "Augmentation std=1", "1", False),
    ("std_2", "Augmentation std=2 (Ours)", "2", False),
    ("std_3", "Augmentation std=3", "3", False),
    ("wo_causal", "w/o Causal", "2", False),
    ("wo_mpc", "w/o MPC Smoothing", "2", False),
    ("wo_sector", "w/o Sector Constraints", "2", False),
    ("wo_nms", "w/o NMS Sampling", "2", False),
    ("wo_regularization", "w/o Regularization", "2", False),
    ("wo_auxiliary", "w/o Auxiliary Losses", "2", False),
)
METRICS = (("collision_pct", "Collision (%)"), ("offroad_pct", "Off-road (%)"),
           ("discomfort_pct", "Discomfort (%)"), ("l2_m", "L2 (m)"))


def collect(runs_dir: Path) -> dict[str, list[dict]]:
    """Reports of every evaluated run under ``runs_dir``, grouped by Table 2 row."""
    grouped: dict[str, list[dict]] = {}
    for report_path in sorted(Path(runs_dir).rglob("report.json")):
        report = json.loads(report_path.read_text())
        if report.get("ablation_row") is not None:
            grouped.setdefault(report["ablation_row"], []).append(report)
    return grouped


def summarise(grouped: dict[str, list[dict]]) -> list[dict]:
    out = []
    for key, label, std, ego in ROWS:
        reports = grouped.get(key, [])
        cells = {}
        for metric, _ in METRICS:
            values = np.array([r[metric] for r in reports], dtype=float)
            cells[metric] = (values.mean(), values.std(ddof=0)) if len(values) else None
        out.append({"row": key, "label": label, "std": std, "ego": ego, "runs": len(reports), "cells": cells})
    return out


def _cell(value, latex: bool) -> str:
    if value is None:
        return "--"
    pm = r"\,$\pm$\," if latex else " ± "
    return f"{value[0]:.2f}{pm}{value[1]:.2f}"


def markdown(rows: list[dict]) -> str:
    head = "| Model | Data.Std | Ego | " + " | ".join(name for _, name in METRICS) + " | runs |"
    lines = [head, "|" + "---|" * (len(METRICS) + 4)]
    for r in rows:
        cells = " | ".join(_cell(r["cells"][m], latex=False) for m, _ in METRICS)
        lines.append(f"| {r['label']} | {r['std']} | {'✓' if r['ego'] else '--'} | {cells} | {r['runs']} |")
    return "\n".join(lines) + "\n"


def latex(rows: list[dict]) -> str:
    lines = [r"\begin{tabular}{@{}lcc|cccc@{}}", r"\toprule",
             r"Model & Data.Std & Ego & " + " & ".join(name.replace("%", r"\%") for _, name in METRICS) + r" \\",
             r"\midrule"]
    for r in rows:
        cells = " & ".join(_cell(r["cells"][m], latex=True) for m, _ in METRICS)
        label = r["label"].replace("%", r"\%")
        ego = r"\checkmark" if r["ego"] else "--"
        lines.append(f"{label} & {r['std']} & {ego} & {cells} " + r"\\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.tables", description=__doc__)
    parser.add_argument("runs_dir", type=Path, help="folder holding the ablation run folders (searched recursively)")
    parser.add_argument("--out", type=Path, default=None, help="write table2.md, table2.tex and table2.png here")
    args = parser.parse_args(argv)
    if not args.runs_dir.is_dir():
        print(f"error: {args.runs_dir} is not a directory", file=sys.stderr)
        return 2
    rows = summarise(collect(args.runs_dir))
    md = markdown(rows)
    print(md, end="")
    missing = [r["label"] for r in rows if r["runs"] == 0]
    if missing:
        print(f"rows without finished runs: {', '.join(missing)}")
    out = args.out or args.runs_dir
    write_text_atomic(out / "table2.md", md)  # creates --out if it does not exist yet
    write_text_atomic(out / "table2.tex", latex(rows))
    plot_table2(rows, METRICS, out / "table2.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The paper's Table 2 (ablations) from finished ablation runs (``python -m pipelines.tables --table 2 RUNS_DIR``).

Every closed-loop ``report.json`` under the folder (written by evaluate.py, with ``ablation_row`` copied from the
evaluated checkpoint's training config) is one run of its Table 2 row; reports of checkpoints outside the
ablations have no row and are ignored. Rows come out in the paper's order with mean +/- std over the runs (seeds)
of each row and the interval over the scenes of its runs pooled; rows without finished runs are listed as missing
rather than silently dropped. Under the table, each row's paired verdicts against the full model ("Ours", the
std=2 row) on the same scenes (``pipelines.tables.verdicts``): the ablation's effect, tested.
"""

from __future__ import annotations

from pathlib import Path

from pipelines.tables.cells import METRICS, caption, cell, latex_text, metric_cells, reports, scene_cells, scene_rows
from pipelines.tables.verdicts import verdict, verdict_lines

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
OURS = "std_2"  # the full model: every ablation is judged against this row


def summarise(runs_dir: Path) -> list[dict]:
    """Table 2's rows in the paper's order: row, label, Data.Std, Ego, runs, cells (metric -> (mean, std) or
    None), scenes (metric -> counts and interval over the pooled scenes, or None), and for every row but Ours with
    runs, verdicts (metric -> (verdict, p, scenes) against Ours, or None)."""
    grouped: dict[str, list[dict]] = {}
    for report in reports(runs_dir):
        if report.get("ablation_row") is not None:
            grouped.setdefault(report["ablation_row"], []).append(report)
    scene_rows_of = {key: [scene_rows(r) for r in runs] for key, runs in grouped.items()}
    rows = []
    for key, label, std, ego in ROWS:
        row = {"row": key, "label": label, "std": std, "ego": ego, "runs": len(grouped.get(key, [])),
               "cells": metric_cells(grouped.get(key, [])), "scenes": scene_cells(scene_rows_of.get(key, []))}
        if key != OURS and key in grouped and OURS in grouped:
            row["verdicts"] = verdict(scene_rows_of[key], scene_rows_of[OURS])
        rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    head = "| Model | Data.Std | Ego | " + " | ".join(name for _, name in METRICS) + " | runs |"
    lines = [head, "|" + "---|" * (len(METRICS) + 4)]
    for r in rows:
        cells = " | ".join(cell(r["cells"][m], latex=False, scenes=r["scenes"][m]) for m, _ in METRICS)
        lines.append(f"| {r['label']} | {r['std']} | {'✓' if r['ego'] else '--'} | {cells} | {r['runs']} |")
    ours = next(r["label"] for r in rows if r["row"] == OURS)
    judged = [((r["label"],), ours, r["verdicts"]) for r in rows if "verdicts" in r]
    return "\n".join(lines + caption(rows, latex=False)
                     + verdict_lines(judged, ("Model",), METRICS, "discomfort and L2")) + "\n"


def latex(rows: list[dict]) -> str:
    lines = [*caption(rows, latex=True), r"\begin{tabular}{@{}lcc|cccc@{}}", r"\toprule",
             r"Model & Data.Std & Ego & " + " & ".join(latex_text(name) for _, name in METRICS) + r" \\",
             r"\midrule"]
    for r in rows:
        cells = " & ".join(cell(r["cells"][m], latex=True, scenes=r["scenes"][m]) for m, _ in METRICS)
        ego = r"\checkmark" if r["ego"] else "--"
        lines.append(f"{latex_text(r['label'])} & {r['std']} & {ego} & {cells} " + r"\\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"

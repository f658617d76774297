"""The paper's Table 1 (closed-loop comparison with the baselines) from finished runs
(``python -m pipelines.tables [RUNS_DIR]``; ``make table1`` trains and evaluates the runs first).

A run is a training run of one Table 1 row on one dataset and seed, evaluated closed loop by evaluate.py: its
``report.json`` names the policy (from the checkpoint), the dataset and the training seed. Rows come out in the
paper's order (its Lyft block, then its nuPlan block) with mean +/- std over the seeds of each row and the
interval over the scenes of all its runs pooled, followed by each dataset's reference policies (constant velocity
and log replay, from the same reports: same scenes; their rows from the first report, the scenes are the same), and
on nuPlan the rule-based planners (``PLANNERS``: the devkit's IDM planner, PDM-Closed), evaluated once on the same
scenes (they are deterministic and untrained). Beside the paper's four columns, nuPlan's closed-loop score (``SCORES``:
mean over seeds, and the bootstrap interval of the pooled scenes' scores) with log-replayed agents (CLS-NR,
``cls_nr``, the run's report) and with the devkit's reactive agents (CLS-R, ``cls_r``, from the run's second
evaluation in ``closed_loop_r/`` beside its report's folder); "--" on Lyft. Each
row has three parameter counts: Table 1's, ours at the paper size (the model built from the row's paper-size
config) and the evaluated checkpoint's (the CPU size that ran), and the training steps of its runs (from each
run's resolved config), so a row trained shorter says so. A row that is not on the platform yet or has no
finished run is printed as such, never dropped.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import pandas as pd

from core.config import CONF_DIR
from pipelines.closed_loop.report import CLS_LABELS, NUPLAN_SCORE, distinct_seed_rows
from pipelines.run_config import RUN_CONFIG, read_run_config, run_max_steps
from pipelines.statistics import bootstrap_interval
from pipelines.tables.cells import (
    METRICS,
    caption,
    cell,
    latex_text,
    metric_cells,
    read_report,
    reports,
    scene_cells,
    scene_rows,
)
from pipelines.tables.verdicts import verdict
from pipelines.tables.verdicts import verdict_lines as paired_lines


@dataclass(frozen=True)
class Row:
    policy: str  # the checkpoint's policy name (pipelines.registry.MODELS)
    label: str
    dataset: str
    table1_params: str  # Table 1's #Params

    @property
    def paper_experiment(self) -> str:
        """The paper-size config of the row (``python train.py experiment=...``)."""
        return f"paper_{self.dataset}" if self.policy == "physvarmix" else f"baseline/{self.policy}"

    @property
    def train_overrides(self) -> list[str]:
        """train.py's overrides for the row at this machine's size (without dataset and seed)."""
        if self.policy == "physvarmix":
            return ["experiment=sample_cpu"]
        return [f"experiment={self.paper_experiment}", "size=sample_cpu"]

    @property
    def available(self) -> bool:
        """Whether the platform has the row's model (its experiment config)."""
        return (CONF_DIR / "experiment" / f"{self.paper_experiment}.yaml").is_file()


# Table 1 of the paper, in its order.
ROWS = (
    Row("raster_perturb", "Raster-perturb", "lyft", "23.6M"),
    Row("bc_perturb", "BC-perturb", "lyft", "1.8M"),
    Row("urban_driver", "UrbanDriver", "lyft", "1.8M"),
    Row("td3_bc", "TD3+BC", "lyft", "2.8M"),
    Row("vector_chauffeur", "Vector-Chauffeur", "lyft", "1.5M"),
    Row("ccil", "CCIL", "lyft", "1.5M"),
    Row("physvarmix", "PhysVarMix", "lyft", "2.5M"),
    Row("lanegcn_perturb", "LaneGCN-perturb", "nuplan", "2.0M"),
    Row("td3_bc", "TD3+BC", "nuplan", "2.8M"),
    Row("vector_chauffeur", "Vector-Chauffeur", "nuplan", "1.5M"),
    Row("ccil", "CCIL", "nuplan", "1.5M"),
    Row("physvarmix", "PhysVarMix", "nuplan", "2.5M"),
)
DATASETS = ("lyft", "nuplan")
REFERENCES = (("constant_velocity", "Constant velocity"), ("log_replay", "Log replay"))
REACTIVE_DIR = "closed_loop_r"  # a run's evaluation with the devkit's CLS-R agents, beside its closed_loop/


@dataclass(frozen=True)
class Score:
    """A column of nuPlan's closed-loop score (Table 1 only): its report.json key, the folder beside the run's
    report that holds the report scoring it (None: the run's own report), and the agents it is scored with."""

    key: str
    folder: str | None
    agents: str

    @property
    def title(self) -> str:
        return CLS_LABELS[self.key]


SCORES = (Score("cls_nr", None, "log-replayed agents"),
          Score("cls_r", REACTIVE_DIR, "IDM agents along the lane graph (the devkit's CLS-R agents)"))
SCORE_CAPTION = ("nuPlan's closed-loop score (higher is better; nuPlan rows only): "
                 + ", ".join(f"{s.title} with {s.agents}" for s in SCORES)
                 + "; mean ± std over training seeds; in brackets the mean of the pooled scenes' scores and its "
                 "bootstrap 95 % interval.")


@dataclass(frozen=True)
class Planner:
    """A rule-based planner row: evaluate.py's ``policy=<policy>``, no checkpoint, on nuPlan."""

    policy: str
    label: str
    module: str  # the module that implements it: the row is on the platform when it exists
    dataset: str = "nuplan"

    @property
    def available(self) -> bool:
        return importlib.util.find_spec(self.module) is not None


PLANNERS = (Planner("idm", "IDM planner", "pipelines.closed_loop.idm_planner"),
            Planner("pdm_closed", "PDM-Closed", "pipelines.closed_loop.pdm_closed"))


def beside(report: dict, folder: str | None) -> dict | None:
    """The report of the run's evaluation in ``folder`` beside the report's own folder (None: the report itself),
    with its ``report_dir``; None where there is none."""
    if folder is None:
        return report
    path = Path(report["report_dir"]).parent / folder / "report.json"
    return read_report(path) if path.is_file() else None


def score_cells(runs: Sequence[dict], reference: str | None = None) -> dict:
    """``SCORES``' cells of a row's runs (their reports), or of the reference policy ``reference`` scored beside
    them, each from the reports in its folder: (mean, population std) over the runs, and over the pooled scenes
    (their per-scene ``nuplan_score``) (None, scenes, mean, bootstrap 95 % interval); None unless every run has it,
    so no cell pools a part of the row's runs."""
    out = {}
    for score in SCORES:
        scored = [s for s in (beside(r, score.folder) for r in runs) if s is not None]
        entries = [s if reference is None else s.get("references", {}).get(reference, {}) for s in scored]
        values = [e[score.key] for e in entries if e.get(score.key) is not None]
        out[score.key] = ((float(np.mean(values)), float(np.std(values))) if values and len(values) == len(runs)
                          else None)
        runs_rows = [scene_rows(s, reference) for s in scored]
        pooled = None
        if runs_rows and len(runs_rows) == len(runs) and all(rows is not None and NUPLAN_SCORE in rows
                                                             for rows in runs_rows):
            scores = pd.concat([distinct_seed_rows(rows)[NUPLAN_SCORE] for rows in runs_rows]).dropna().to_numpy(float)
            if len(scores):
                pooled = (None, len(scores), float(scores.mean()), bootstrap_interval(scores))
        out[f"{score.key}_scenes"] = pooled
    return out


@cache
def paper_size_params(experiment: str) -> int:
    """Trainable parameters of the model ``experiment`` builds (its paper size)."""
    from hydra.utils import instantiate  # the model code only when counting

    from modules.summary import compose_model_config, trainable_parameters

    return trainable_parameters(instantiate(compose_model_config([f"experiment={experiment}"])).model)


def training_steps(report: dict) -> int | None:
    """The steps the evaluated checkpoint was trained (the report's ``train_steps``); for a report from before
    it recorded them, the max_steps of its training run (its ``config_resolved.yaml``), None if the run is gone."""
    if report.get("train_steps") is not None:
        return report["train_steps"]
    config = Path(report["train_run"]) / RUN_CONFIG
    return run_max_steps(read_run_config(config), config) if config.is_file() else None


def summarise(runs_dir: Path, rows: Sequence[Row] = ROWS, count_params: bool = True) -> list[dict]:
    """Table 1's rows in the paper's order, each dataset's references after its block. Each row: label, dataset,
    kind (``model`` / ``reference``), status, runs, seeds, steps, the three parameter counts, cells (metric ->
    (mean, std) or None), scenes (metric -> counts and interval over the pooled scenes, or None)."""
    grouped: dict[tuple[str, str], list[dict]] = {}
    planned: dict[tuple[str, str], list[dict]] = {}
    planners = {p.policy for p in PLANNERS}
    companions = {s.folder for s in SCORES if s.folder is not None}  # read beside their runs' reports (score_cells)
    for report in reports(runs_dir):  # a checkpoint scored on another dataset than its own is no Table 1 run
        if Path(report["report_dir"]).name in companions:
            continue
        if report.get("train_run") is not None and report.get("train_dataset") in (None, report["dataset"]):
            grouped.setdefault((report["policy"], report["dataset"]), []).append(report)
        elif report.get("train_run") is None and report["policy"] in planners:
            planned.setdefault((report["policy"], report["dataset"]), []).append(report)
    out = []
    for dataset in DATASETS:
        for row in (r for r in rows if r.dataset == dataset):
            runs = grouped.get((row.policy, dataset), [])
            status = "" if runs else ("no finished run" if row.available else "not on the platform yet")
            out.append({"label": row.label, "dataset": dataset, "kind": "model", "status": status, "runs": len(runs),
                        "seeds": sorted(r.get("train_seed") for r in runs),
                        "steps": sorted({s for s in map(training_steps, runs) if s is not None}),
                        "table1_params": row.table1_params,
                        "paper_params": paper_size_params(row.paper_experiment) if row.available and count_params
                        else None,
                        "run_params": sorted({r["num_params"] for r in runs}), "cells": metric_cells(runs),
                        "scenes": scene_cells([scene_rows(r) for r in runs]),
                        "scores": score_cells(runs),
                        "runs_rows": [scene_rows(r) for r in runs],
                        "constant_velocity_rows": [scene_rows(r, "constant_velocity") for r in runs]})
        out += [planner_row(p, planned.get((p.policy, dataset), [])) for p in PLANNERS if p.dataset == dataset]
        scored = [r for (_, d), reports_ in grouped.items() if d == dataset for r in reports_]
        for key, label in REFERENCES:
            sources = [r for r in scored if key in r.get("references", {})][:1]  # every report: the same scenes
            refs = [r["references"][key] for r in sources]
            out.append({"label": label, "dataset": dataset, "kind": "reference", "status": "" if refs else
                        "no finished run", "runs": len(refs), "seeds": [], "steps": [], "table1_params": "",
                        "paper_params": None,
                        "run_params": [], "cells": metric_cells(refs),
                        "scenes": scene_cells([scene_rows(r, key) for r in sources]),
                        "scores": score_cells(sources, key)})
    add_verdicts(out)
    return out


def planner_row(planner: Planner, runs: list[dict]) -> dict:
    """A planner's row from its evaluations (one expected: it is deterministic), with the per-scene rows its paired
    verdicts need."""
    status = "" if runs else ("no finished run" if planner.available else "not on the platform yet")
    rows = [scene_rows(r) for r in runs]
    return {"label": planner.label, "dataset": planner.dataset, "kind": "planner", "status": status,
            "runs": len(runs), "seeds": [], "steps": [], "table1_params": "", "paper_params": None, "run_params": [],
            "cells": metric_cells(runs), "scenes": scene_cells(rows), "scores": score_cells(runs),
            "runs_rows": rows, "constant_velocity_rows": [scene_rows(r, "constant_velocity") for r in runs]}


def add_verdicts(rows: list[dict]) -> None:
    """Each model row's paired verdicts (``pipelines.tables.verdicts``) against constant velocity, evaluated beside
    each of its runs on the same scenes, and against PhysVarMix's row of its dataset; the per-scene rows they were
    computed from are dropped from the row afterwards."""
    models = [r for r in rows if r["kind"] in ("model", "planner")]
    physvarmix = {r["dataset"]: r for r in models if r["label"] == "PhysVarMix"}
    for r in models:
        against = {"constant velocity": r["constant_velocity_rows"]}
        if r["dataset"] in physvarmix and physvarmix[r["dataset"]] is not r:
            against["PhysVarMix"] = physvarmix[r["dataset"]]["runs_rows"]
        r["verdicts"] = {name: verdict(r["runs_rows"], other) for name, other in against.items()}
    for r in models:
        del r["runs_rows"], r["constant_velocity_rows"]


def verdict_lines(rows: list[dict]) -> list[str]:
    """Markdown: each model row's verdicts, one line per row and reference (paired over scenes, p < 0.05)."""
    judged = [((r["label"], r["dataset"]), name, v) for r in rows if r["kind"] in ("model", "planner") and r["runs"]
              for name, v in r["verdicts"].items()]
    return paired_lines(judged, ("Model", "Dataset"), [*METRICS, ("cls", "nuPlan score")],
                        "discomfort, L2 and nuPlan's score", "lower, but a higher score")


def _millions(count: int | None) -> str:
    return "" if count is None else f"{count / 1e6:.2f}M"


def _run_params(row: dict) -> str:
    return "/".join(_millions(n) for n in row["run_params"])


def _steps(row: dict) -> str:
    return "/".join(map(str, row["steps"]))


def row_cells(row: dict, latex: bool) -> list[str]:
    """The row's cells: the paper's four columns, then ``SCORES``."""
    return ([cell(row["cells"][m], latex=latex, scenes=row["scenes"][m]) for m, _ in METRICS]
            + [cell(row["scores"][s.key], latex=latex, scenes=row["scores"][f"{s.key}_scenes"]) for s in SCORES])


def column_titles() -> list[str]:
    """The titles of ``row_cells``' columns."""
    return [name for _, name in METRICS] + [s.title for s in SCORES]


def markdown(rows: list[dict]) -> str:
    head = ("| Model | Dataset | #Params (Table 1) | #Params (ours, paper size) | #Params (run) | "
            + " | ".join(column_titles()) + " | seeds | steps |")
    lines = [head, "|" + "---|" * (len(column_titles()) + 7)]
    for r in rows:
        cells = " | ".join(row_cells(r, latex=False))
        seeds = ",".join(map(str, r["seeds"])) or r["status"] or "--"
        lines.append(f"| {r['label']} | {r['dataset']} | {r['table1_params']} | {_millions(r['paper_params'])} | "
                     f"{_run_params(r)} | {cells} | {seeds} | {_steps(r)} |")
    return "\n".join(lines + caption(rows, latex=False) + [SCORE_CAPTION] + verdict_lines(rows)) + "\n"


def latex(rows: list[dict]) -> str:
    lines = [*caption(rows, latex=True), r"\begin{tabular}{@{}lccccc|" + "c" * len(column_titles()) + "@{}}",
             r"\toprule",
             r"Model & Dataset & \#Params (Table 1) & \#Params (ours) & \#Params (run) & Steps & "
             + " & ".join(map(latex_text, column_titles())) + r" \\", r"\midrule"]
    previous = None
    for r in rows:
        if previous is not None and r["dataset"] != previous:
            lines.append(r"\midrule")
        previous = r["dataset"]
        cells = " & ".join(row_cells(r, latex=True))
        lines.append(f"{latex_text(r['label'])} & {r['dataset']} & {r['table1_params']} & "
                     f"{_millions(r['paper_params'])} & {_run_params(r)} & {_steps(r)} & {cells} " + r"\\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"

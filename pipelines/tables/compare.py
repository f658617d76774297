"""``python -m pipelines.tables.compare RUN_A RUN_B [--json PATH]``: a paired comparison of two closed-loop
evaluations on the same scenes.

A RUN is an evaluation run folder (evaluate.py's: report.json and per_scene.csv), or ``FOLDER:POLICY`` for a
reference policy evaluated beside it (its rows in per_scene_references.csv), e.g.
``outputs/evaluate/x:constant_velocity``.
The runs' per-scene rows are paired on (scene, seed) (on the scene alone when each run has one seed, or every seed
of both runs repeats one rollout; a run with one rollout per scene is paired with each seed of the other), and
each metric gets A's and B's value, the mean paired difference A - B with a
95 % paired bootstrap interval, a p-value and a verdict: exact McNemar for the 0/1 rates, paired bootstrap and
Wilcoxon signed-rank for L2 and discomfort (a verdict needs both below 0.05). Lower is better for every metric but
nuPlan's score and its sub-metrics (per_scene.csv's ``nuplan_score`` and the ``NUPLAN_SUB_METRICS``: shares of
scenes passing, or mean scores), where higher is better; the multipliers' McNemar counts are of failing scenes.
Two runs on different scenes or datasets are refused: intersecting them would compare other scenes than either
run's report.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from core.atomic import write_text_atomic
from core.errors import InputError, print_error
from pipelines.closed_loop.report import (
    HIGHER_IS_BETTER,
    MEAN_COLUMNS,
    NUPLAN_SCORE,
    NUPLAN_SUB_METRICS,
    RATE_COLUMNS,
    SECONDARY,
    TABLE1,
    distinct_seed_rows,
    report_key,
)
from pipelines.statistics import exact_mcnemar, paired_bootstrap, wilcoxon_p

ALPHA = 0.05
LABELS = dict(TABLE1 + SECONDARY)  # report key -> label, in the order the comparison lists them
# the labels of the columns where higher is better (report.HIGHER_IS_BETTER), in that order
HIGHER_LABELS = {NUPLAN_SCORE: "nuPlan score (higher is better)",
                 **{c: f"nuPlan {label} (higher is better)" for c, label in NUPLAN_SUB_METRICS}}
KEY_COLUMNS = ("scene_id", "seed")


@dataclass(frozen=True)
class Run:
    spec: str  # as given on the command line
    policy: str
    dataset: str | None
    split: str | None
    rows: pd.DataFrame  # per_scene.csv's rows of the policy


def _read_report(folder: Path) -> dict:
    path = folder / "report.json"
    if not path.is_file():
        raise InputError(f"{folder}: no report.json (not an evaluate.py run folder)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON ({err})") from None


def _read_rows(path: Path, what: str) -> pd.DataFrame:
    if not path.is_file():
        raise InputError(f"{path.parent}: no {path.name} ({what})")
    try:
        rows = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise InputError(f"{path}: not a readable CSV ({err})") from None
    missing = [c for c in KEY_COLUMNS if c not in rows]
    if missing:
        raise InputError(f"{path}: no {' or '.join(missing)} column")
    return rows


def load_run(spec: str) -> Run:
    """The run folder (or ``FOLDER:POLICY``) ``spec`` names, with its policy's per-scene rows."""
    folder, policy = Path(spec), None
    if ":" in spec and not folder.is_dir():
        head, policy = spec.rsplit(":", 1)
        folder = Path(head)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such evaluation run folder")
    report = _read_report(folder)
    own, references = report.get("policy"), report.get("references", {})
    if policy is None or policy == own:
        rows = _read_rows(folder / "per_scene.csv", "a closed-loop evaluation writes it; an open-loop one has none")
    elif policy in references:
        everyone = _read_rows(folder / "per_scene_references.csv", "evaluations before scene-level intervals lack "
                              "it: evaluate again")
        rows = everyone[everyone["policy"] == policy].drop(columns="policy")
        if rows.empty:
            raise InputError(f"{folder / 'per_scene_references.csv'}: no rows of {policy}")
    else:
        raise InputError(f"{folder}: no policy {policy!r} was evaluated there (its policies: "
                         f"{', '.join([own, *references])})")
    if rows.duplicated(list(KEY_COLUMNS)).any():
        raise InputError(f"{spec}: more than one row for a scene and seed")
    return Run(spec, policy or own, report.get("dataset"), report.get("split"), rows)


def _seeds(rows: pd.DataFrame) -> list[int]:
    return sorted(int(s) for s in rows["seed"].unique())


def _first(names: list[str]) -> str:
    return f" (first: {', '.join(names[:3])})" if names else ""


def check_same_scenes(a: Run, b: Run) -> None:
    """Refuse runs of different datasets or scene sets: their differences would not be paired ones."""
    if a.dataset != b.dataset:
        raise InputError(f"RUN_A ({a.spec}) is an evaluation on {a.dataset} and RUN_B ({b.spec}) on {b.dataset}: "
                         "compare runs of one dataset")
    scenes_a, scenes_b = set(a.rows["scene_id"]), set(b.rows["scene_id"])
    only_a, only_b = sorted(scenes_a - scenes_b), sorted(scenes_b - scenes_a)
    if only_a or only_b:
        raise InputError(f"RUN_A ({a.spec}) and RUN_B ({b.spec}) were evaluated on different scenes: "
                         f"{len(only_a)} only in A{_first(only_a)}, {len(only_b)} only in B{_first(only_b)}")


def pair(a: Run, b: Run) -> tuple[pd.DataFrame, pd.DataFrame, list[str], list[str]]:
    """(A's rows, B's rows, aligned row for row; the key they were paired on; notes on how)."""
    check_same_scenes(a, b)
    rows_a, rows_b = distinct_seed_rows(a.rows), distinct_seed_rows(b.rows)
    if len(_seeds(rows_a)) == len(_seeds(rows_b)) == 1:
        keys = ["scene_id"]
        notes = [f"every seed of {name} ({', '.join(map(str, _seeds(run.rows)))}) repeats one rollout: counted once"
                 for name, run in (("A", a), ("B", b)) if len(_seeds(run.rows)) > 1]
        if _seeds(rows_a) != _seeds(rows_b):
            notes.append(f"A has seed {_seeds(rows_a)[0]} and B seed {_seeds(rows_b)[0]}: paired on scene_id alone")
    elif len(_seeds(rows_a)) == 1 or len(_seeds(rows_b)) == 1:  # one rollout per scene beside several
        name, one, many = ("A", rows_a, b.rows) if len(_seeds(rows_a)) == 1 else ("B", rows_b, a.rows)
        spread = pd.concat([one.assign(seed=seed) for seed in _seeds(many)])
        rows_a, rows_b = (spread, many) if name == "A" else (many, spread)
        keys = list(KEY_COLUMNS)
        notes = [f"{name} has one rollout per scene (seed {_seeds(one)[0]}), paired with each of the other run's "
                 f"seeds ({', '.join(map(str, _seeds(many)))}); N counts scene x seed rows, and a scene's seeds are "
                 "not independent scenes"]
    elif _seeds(a.rows) == _seeds(b.rows):
        rows_a, rows_b, keys = a.rows, b.rows, list(KEY_COLUMNS)
        notes = [f"N counts scene x seed rows (seeds {', '.join(map(str, _seeds(a.rows)))}), "
                 "and a scene's seeds are not independent scenes"]
    else:
        raise InputError(f"RUN_A ({a.spec}) was evaluated with seeds {_seeds(a.rows)} and RUN_B ({b.spec}) with "
                         f"{_seeds(b.rows)}: compare runs of the same seeds")
    indexed_a, indexed_b = rows_a.set_index(keys).sort_index(), rows_b.set_index(keys).sort_index()
    if not indexed_a.index.equals(indexed_b.index):
        raise InputError(f"RUN_A ({a.spec}) and RUN_B ({b.spec}) hold different scene and seed rows: "
                         "some seed misses scenes")
    return indexed_a, indexed_b, keys, notes


def _is_binary(values: pd.Series) -> bool:
    return (pd.api.types.is_numeric_dtype(values) and len(values) > 0
            and bool(np.isin(values.to_numpy(float), (0.0, 1.0)).all()))


def metric_columns(rows_a: pd.DataFrame, rows_b: pd.DataFrame) -> list[tuple[str, str]]:
    """(column, ``rate`` or ``mean``) of every metric both runs hold, in Table 1's then the secondary order: the
    rate columns, L2 and discomfort, any other column that is 0/1 in both runs (a new rate), then nuPlan's score
    and sub-metrics (a mean, or a rate where 0/1 in both runs)."""
    common = [c for c in rows_a.columns if c in rows_b.columns and c != "seed"]
    scores = [c for c in common if c in HIGHER_IS_BETTER]
    common = [c for c in common if c not in HIGHER_IS_BETTER]
    kinds = [(c, "mean") for c in common if c in MEAN_COLUMNS]
    kinds += [(c, "rate") for c in common if c in RATE_COLUMNS or (
        c not in MEAN_COLUMNS and _is_binary(rows_a[c]) and _is_binary(rows_b[c]))]
    order = list(LABELS)
    kinds = sorted(kinds, key=lambda ck: order.index(report_key(ck[0])) if report_key(ck[0]) in order else len(order))
    return kinds + [(c, "rate" if _is_binary(rows_a[c]) and _is_binary(rows_b[c]) else "mean")
                    for c in sorted(scores, key=HIGHER_IS_BETTER.index)]


def verdict(diff: float, p: float, higher_is_better: bool = False) -> str:
    """Lower is better unless ``higher_is_better``; anything not separated at p < 0.05 is called so, whatever the
    means say."""
    if p >= ALPHA or diff == 0:
        return "not separated"
    return "A better" if (diff > 0) == higher_is_better else "B better"


def _rate(column: str, a: np.ndarray, b: np.ndarray, specs: tuple[str, str], higher_is_better: bool = False) -> dict:
    for values, spec in zip((a, b), specs, strict=True):
        if not np.isin(values, (0.0, 1.0)).all():
            raise InputError(f"{spec}: column {column} holds values other than 0/1")
    failed_a, failed_b = (1 - a, 1 - b) if higher_is_better else (a, b)
    only_a, only_b = int(((failed_a == 1) & (failed_b == 0)).sum()), int(((failed_a == 0) & (failed_b == 1)).sum())
    diff, lo, hi, _ = paired_bootstrap(100 * (a - b))
    p = exact_mcnemar(only_a, only_b)
    return {"test": "exact McNemar", "a": 100 * float(a.mean()), "b": 100 * float(b.mean()), "diff": diff,
            "ci": [lo, hi], "p": p, "failed_only_in_a": only_a, "failed_only_in_b": only_b, "n": len(a),
            "verdict": verdict(diff, p, higher_is_better)}


def _mean(a: np.ndarray, b: np.ndarray, higher_is_better: bool = False) -> dict:
    both = ~np.isnan(a) & ~np.isnan(b)  # a scene without evaluated frames has no value
    a, b = a[both], b[both]
    diff, lo, hi, p_bootstrap = paired_bootstrap(a - b)
    p_wilcoxon = wilcoxon_p(a - b)
    p = max(p_bootstrap, p_wilcoxon)
    return {"test": "paired bootstrap + Wilcoxon", "a": float(a.mean()) if len(a) else math.nan,
            "b": float(b.mean()) if len(b) else math.nan, "diff": diff, "ci": [lo, hi], "p": p,
            "p_bootstrap": p_bootstrap, "p_wilcoxon": p_wilcoxon, "n": len(a),
            "verdict": verdict(diff, p, higher_is_better)}


def compare(a: Run, b: Run) -> dict:
    """The comparison of two runs: what was paired and how, and per metric the values, the difference A - B
    with its 95 % interval, the p-value(s), N and the verdict."""
    rows_a, rows_b, keys, notes = pair(a, b)
    metrics = []
    for column, kind in metric_columns(rows_a, rows_b):
        values_a, values_b = rows_a[column].to_numpy(float), rows_b[column].to_numpy(float)
        higher = column in HIGHER_IS_BETTER
        result = (_rate(column, values_a, values_b, (a.spec, b.spec), higher) if kind == "rate"
                  else _mean(values_a, values_b, higher))
        key = column if higher else report_key(column)
        label = (HIGHER_LABELS[column] + (" %" if kind == "rate" else "")) if higher \
            else LABELS.get(key, f"{column} %")
        metrics.append({"metric": key, "label": label, "kind": kind, "higher_is_better": higher, **result})
    return {"a": {"run": a.spec, "policy": a.policy}, "b": {"run": b.spec, "policy": b.policy},
            "dataset": a.dataset, "split": a.split, "paired_on": keys, "notes": notes, "alpha": ALPHA,
            "metrics": metrics}


def _number(value: float, digits: int = 2) -> str:
    return "–" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def _p_cell(metric: dict) -> str:
    if metric["kind"] == "rate":
        return f"{metric['p']:.3g} (failed by A only {metric['failed_only_in_a']}, B only {metric['failed_only_in_b']})"
    return f"{metric['p']:.3g} (bootstrap {metric['p_bootstrap']:.3g}, Wilcoxon {metric['p_wilcoxon']:.3g})"


def markdown(comparison: dict) -> str:
    a, b = comparison["a"], comparison["b"]
    lines = [f"A: {a['run']} ({a['policy']}); B: {b['run']} ({b['policy']}); "
             f"{comparison['dataset']} / {comparison['split']}, paired on {' and '.join(comparison['paired_on'])}",
             *[f"note: {n}" for n in comparison["notes"]], "",
             "| Metric | A | B | A - B (95 % CI) | p | Test | N | Verdict |", "|---|---|---|---|---|---|---|---|"]
    for m in comparison["metrics"]:
        lo, hi = m["ci"]
        lines.append(f"| {m['label']} | {_number(m['a'])} | {_number(m['b'])} | {_number(m['diff'])} "
                     f"({_number(lo)} to {_number(hi)}) | {_p_cell(m)} | {m['test']} | {m['n']} | {m['verdict']} |")
    lines += ["", "Lower is better for every metric not marked higher is better; a verdict needs p < 0.05 (L2 and "
              "discomfort: both tests). Rates "
              "are % of the paired scenes, their difference in points with a paired bootstrap interval; L2 and "
              "discomfort are means of the per-scene values (the reports' own pool frames)."]
    return "\n".join(lines) + "\n"


def _json_ready(value):
    """NaN as null, so the file is strict JSON."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_ready(v) for v in value]
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tables.compare", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_a", metavar="RUN_A", help="an evaluation run folder, or FOLDER:POLICY for a reference")
    parser.add_argument("run_b", metavar="RUN_B", help="the run to pair it with, on the same scenes")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH", help="also write the comparison here")
    args = parser.parse_args(argv)
    try:
        comparison = compare(load_run(args.run_a), load_run(args.run_b))
    except InputError as err:
        return print_error(err)
    print(markdown(comparison), end="")
    if args.json is not None:
        write_text_atomic(args.json, json.dumps(_json_ready(comparison), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What an evaluation writes: report.json (means and std over seeds, scene-level counts and intervals, and the
reference policies' on the same scenes and seeds), report.md (rows in Table 1's columns, the model's beside the
references, the secondary metrics, figures), per_scene.csv, per_scene_references.csv, and the rollouts as a
Parquet table. Open-loop reports have the open-loop columns instead. Where per_scene.csv has nuPlan's score
(``nuplan_score``, ``pipelines.closed_loop.nuplan_score``), the report gains ``cls_nr`` (``cls_r`` with lane-graph
IDM agents, ``cls_path_idm`` with IDM agents on their logged paths) and the mean of every sub-metric
(``nuplan_summary``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from core.atomic import atomic_path, write_text_atomic
from pipelines.statistics import bootstrap_interval, wilson_interval

if TYPE_CHECKING:  # the tables and the compare command read reports without the simulator (and torch)
    from pipelines.closed_loop.simulator import Rollout

TABLE1 = (("collision_pct", "Collision %"), ("offroad_pct", "Off-road %"), ("discomfort_pct", "Discomfort %"),
          ("l2_m", "L2 m"))
OPEN_LOOP = (("ade_m", "ADE m"), ("fde_m", "FDE m"), ("min_ade_m", "minADE m"), ("min_fde_m", "minFDE m"),
             ("miss_rate", "Miss rate"))
SECONDARY = (("offroad_lateral_pct", "Off-road, 2 m lateral %"), ("offroad_l5kit_pct", "Off-road, l5kit 4 m %"),
             ("offroad_drivable_pct", "Off-road, drivable area 0.3 m %"),
             ("comfort_violation_pct", "Not ego_is_comfortable (nuPlan) %"),
             ("collision_l5kit_front_pct", "l5kit collision front %"), ("collision_l5kit_rear_pct", "l5kit rear %"),
             ("collision_l5kit_side_pct", "l5kit side %"), ("l5kit_failed_pct", "l5kit failed (any validator) %"))
# per_scene.csv's metric columns: per-scene means over the scene's frames, and 0/1 per scene (failed or not) for
# every other rate the report lists.
MEAN_COLUMNS = ("l2", "discomfort")
RATE_COLUMNS = tuple(key.removesuffix("_pct") for key, _ in TABLE1 + SECONDARY
                     if key.endswith("_pct") and key.removesuffix("_pct") not in MEAN_COLUMNS)


# nuPlan's closed-loop score: per_scene.csv's columns (pipelines/closed_loop/nuplan_score.py), averaged over scenes.
# Kept apart from the torch-free report readers' imports: the names are repeated here, checked equal in a test.
NUPLAN_SCORE = "nuplan_score"
NUPLAN_SUB_METRICS = (
    ("nuplan_no_at_fault_collisions", "No at-fault collisions"),
    ("nuplan_drivable_area_compliance", "Drivable area"),
    ("nuplan_driving_direction_compliance", "Driving direction"),
    ("nuplan_making_progress", "Making progress"),
    ("nuplan_progress", "Progress"),
    ("nuplan_ttc", "TTC"),
    ("nuplan_speed_limit", "Speed limit"),
    ("nuplan_comfort", "Comfort"),
)
# per_scene.csv's columns where higher is better (every other metric column: lower is better)
HIGHER_IS_BETTER = (NUPLAN_SCORE, *(column for column, _ in NUPLAN_SUB_METRICS))


# nuPlan's score's report key and title by agent model: log-replayed (the devkit's CLS-NR agents), IDM along the lane
# graph (its CLS-R agents), IDM along the logged paths (neither)
CLS_LABELS = {"cls_nr": "CLS-NR", "cls_r": "CLS-R",
              "cls_path_idm": "CLS, IDM agents on their logged paths (not CLS-R)"}


def cls_key(meta: dict) -> str:
    """The report key of nuPlan's score for a run's meta (``reactive_agents``, ``reactive_model``)."""
    if not meta.get("reactive_agents"):
        return "cls_nr"
    return "cls_r" if meta.get("reactive_model") == "lane_graph" else "cls_path_idm"


def nuplan_summary(per_scene: pd.DataFrame, key: str = "cls_nr") -> dict:
    """nuPlan's score of a run's per-scene rows (every rank's, gathered): ``key`` and ``key_std``, the mean over
    seeds of each seed's mean over scenes (the devkit's final score is the plain mean over scenarios) and its
    standard deviation over seeds; ``key_scene_mean``, ``key_scenes`` and ``key_ci``, the mean of the per-scene
    scores of ``distinct_seed_rows`` and its bootstrap 95 % interval over scenes; each sub-metric's mean over
    scenes (a multiplier's is the share of scenes passing it) with ``_std`` over seeds. Scenes without a score (NaN:
    too short to score) are left out. Empty without a ``nuplan_score`` column."""
    if NUPLAN_SCORE not in per_scene:
        return {}
    out: dict = {}
    by_seed = per_scene.groupby("seed", sort=True)
    for column, name in ((NUPLAN_SCORE, key), *((c, c) for c, _ in NUPLAN_SUB_METRICS)):
        if column not in per_scene:
            continue
        means = by_seed[column].mean().dropna().to_numpy(float)
        out[name] = float(means.mean()) if len(means) else None
        out[f"{name}_std"] = float(means.std(ddof=1)) if len(means) > 1 else 0.0
    values = distinct_seed_rows(per_scene)[NUPLAN_SCORE].dropna().to_numpy(float)
    out[f"{key}_scene_mean"] = float(values.mean()) if len(values) else None
    out[f"{key}_scenes"] = len(values)
    out[f"{key}_ci"] = _finite_or_none(bootstrap_interval(values))
    return out


def report_key(column: str) -> str:
    """The report.json key of a per_scene.csv column."""
    return "l2_m" if column == "l2" else f"{column}_pct"


def summarise(per_seed: list[dict[str, float]]) -> dict[str, float]:
    """Mean and (sample) standard deviation over seeds of every metric: ``name`` and ``name_std``."""
    out = {}
    for name in per_seed[0]:
        values = np.array([s[name] for s in per_seed])
        out[name] = float(values.mean())
        out[f"{name}_std"] = float(values.std(ddof=1)) if len(values) > 1 else 0.0
    return out


def distinct_seed_rows(per_scene: pd.DataFrame) -> pd.DataFrame:
    """The rows of ``per_scene``, or the first seed's alone when every other seed repeats them value for value:
    a deterministic policy replays one rollout per seed, and counting the copies as more scenes would narrow
    every interval by the square root of the number of seeds."""
    values = [c for c in per_scene.select_dtypes("number").columns if c != "seed"]
    by_seed = [rows.sort_values("scene_id") for _, rows in per_scene.groupby("seed", sort=True)]
    first = by_seed[0]
    for other in by_seed[1:]:
        if other["scene_id"].tolist() != first["scene_id"].tolist() or not np.array_equal(
                other[values].to_numpy(float), first[values].to_numpy(float), equal_nan=True):
            return per_scene
    return first


def _finite_or_none(pair: tuple[float, float]) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in pair]


def pooled_intervals(rows: pd.DataFrame) -> dict:
    """Scene-level uncertainty of per-scene rows taken as they are, each row one scene: for each rate
    ``<key>_failed``, ``<key>_scenes`` and its Wilson 95 % interval ``<key>_ci`` (percent); for L2 and discomfort
    the mean of the per-scene values ``<key>_scene_mean`` (the report's own value pools frames), ``<key>_scenes``
    and its bootstrap 95 % interval over scenes ``<key>_ci``."""
    out: dict = {}
    for column in RATE_COLUMNS:
        if column in rows:
            key, outcomes = report_key(column), rows[column].dropna()
            failed, scenes = int(outcomes.sum()), len(outcomes)
            out[f"{key}_failed"], out[f"{key}_scenes"] = failed, scenes
            out[f"{key}_ci"] = _finite_or_none(wilson_interval(failed, scenes))
    for column in MEAN_COLUMNS:
        if column in rows:
            key, values = report_key(column), rows[column].dropna().to_numpy(float)
            out[f"{key}_scene_mean"] = float(values.mean()) if len(values) else None
            out[f"{key}_scenes"] = len(values)
            out[f"{key}_ci"] = _finite_or_none(bootstrap_interval(values))
    return out


def scene_intervals(per_scene: pd.DataFrame) -> dict:
    """A run's ``pooled_intervals`` over the rows of its seeds (``distinct_seed_rows``), and
    ``scene_interval_seeds``, the seeds whose rows were pooled."""
    rows = distinct_seed_rows(per_scene)
    return {"scene_interval_seeds": sorted(int(s) for s in rows["seed"].unique()), **pooled_intervals(rows)}


def rollout_table(rollout: Rollout) -> pa.Table:
    """One row per scene and frame up to the scene's end: the simulated and the logged ego pose (world)."""
    rows, frames = np.nonzero(rollout.log_valid & (np.cumsum(rollout.mask[:, ::-1], axis=1)[:, ::-1] > 0))
    return pa.table({
        "scene_id": pa.array(np.asarray(rollout.scene_ids, object)[rows], pa.string()),
        "seed": pa.array(np.full(len(rows), rollout.seed), pa.int32()),
        "step": pa.array(frames, pa.int32()),
        "time_s": rollout.time_s[rows, frames],
        "simulated": rollout.simulated[rows, frames],
        **{f"{who}_{axis}": pose[rows, frames, i]
           for who, pose in (("sim", rollout.sim_pose), ("log", rollout.log_pose))
           for i, axis in enumerate(("x", "y", "yaw"))},
    })


def write_rollouts(tables: list[pa.Table], path: Path) -> None:
    with atomic_path(path) as tmp:
        pq.write_table(pa.concat_tables(tables), tmp, compression="zstd")


def _interval(ci: list[float | None], digits: int) -> str:
    return "–" if None in ci else f"{ci[0]:.{digits}f}-{ci[1]:.{digits}f}"


def _cell(summary: dict, name: str) -> str:
    """Mean ± std over seeds and, where the report has them, the scene counts and interval beside it."""
    if name not in summary:
        return "–"
    text = f"{summary[name]:.2f} ± {summary[name + '_std']:.2f}"
    if f"{name}_failed" in summary:
        counts = f"{summary[name + '_failed']}/{summary[name + '_scenes']}"
        text += f" ({counts}, 95 % CI {_interval(summary[name + '_ci'], 1)})"
    elif f"{name}_ci" in summary:
        mean = summary[f"{name}_scene_mean"]
        mean_text = "–" if mean is None else f"{mean:.2f}"
        text += f" (scene mean {mean_text}, 95 % CI {_interval(summary[name + '_ci'], 2)})"
    return text


def _uncertainty_note(summary: dict) -> list[str]:
    """What the ± and the brackets of a closed-loop report's cells are, and which seeds' rows the brackets pool."""
    if "scene_interval_seeds" not in summary:
        return []
    pooled = summary["scene_interval_seeds"]
    if len(pooled) > 1:
        rows = f"per_scene.csv's rows of seeds {', '.join(map(str, pooled))} pooled, so N counts scene x seed rows"
    else:
        rows = (f"one row of per_scene.csv per scene (seed {pooled[0]}; seeds that repeat its rollout exactly are "
                "not counted again)")
    return ["± is the standard deviation over evaluation seeds. In brackets, over scenes: for rates the failed "
            "scenes / scenes and the Wilson 95 % interval, for L2 and discomfort the mean of the per-scene values "
            f"(the cell's value pools frames) and its bootstrap 95 % interval; {rows}.", ""]


def _score(value: float | None, std: float | None = None) -> str:
    if value is None:
        return "–"
    return f"{value:.3f}" if std is None else f"{value:.3f} ± {std:.3f}"


def _nuplan_rows(summary: dict, meta: dict, references: dict[str, dict]) -> list[str]:
    """The section of nuPlan's closed-loop score: the score with its scene interval and every sub-metric, for the
    run and the references; nothing when the run has no score."""
    key = cls_key(meta)
    if key not in summary:
        return []
    label = CLS_LABELS[key]
    agents = {"cls_nr": "log-replayed agents", "cls_r": "the devkit's lane-graph IDM agents",
              "cls_path_idm": "IDM agents on their logged paths, not the lane-graph ones"}[key]
    controller = ("The ego follows the plan through the devkit's LQR tracker and kinematic bicycle"
                  if meta.get("ego_controller") == "lqr" else "Poses are placed on the plan: no LQR tracker")
    lines = [f"## nuPlan's closed-loop score ({label})", "",
             "Per scene, the devkit's score (docs/nuplan-metrics.md): the product of the four multipliers times "
             "(5 progress + 5 TTC + 4 speed limit + 2 comfort) / 16; the cell is the mean over scenes, ± the "
             "standard deviation over seeds, in brackets the scenes and the bootstrap 95 % interval over scenes. "
             "Sub-metrics are means over scenes (for the four multipliers: the share of scenes passing). "
             + controller + "; " + agents + " (docs/evaluation.md).", "",
             f"| Method | {label} | " + " | ".join(name for _, name in NUPLAN_SUB_METRICS) + " |",
             "|---|---|" + "---|" * len(NUPLAN_SUB_METRICS)]
    rows = [(f"**{meta['policy']}**", summary)] + [(f"{name} (reference)", ref) for name, ref in references.items()]
    for name, values in rows:
        if key not in values:
            continue
        cell = _score(values[key], values.get(f"{key}_std"))
        if f"{key}_ci" in values:
            cell += f" ({values[f'{key}_scenes']} scenes, 95 % CI {_interval(values[f'{key}_ci'], 3)})"
        lines.append(f"| {name} | {cell} | " + " | ".join(_score(values.get(c)) for c, _ in NUPLAN_SUB_METRICS)
                     + " |")
    return [*lines, ""]


def _rows(summary: dict[str, float], meta: dict, references: dict[str, dict[str, float]],
          columns: tuple[tuple[str, str], ...]) -> list[str]:
    """The table of the run's row and, below it, the reference policies' rows (same scenes and seeds)."""
    params = f"{meta['num_params'] / 1e6:.2f}M" if meta["num_params"] else "–"
    lines = ["| Method | #Params | " + " | ".join(label for _, label in columns) + " |",
             "|---|---|" + "---|" * len(columns),
             f"| **{meta['policy']}** | {params} | " + " | ".join(_cell(summary, k) for k, _ in columns) + " |"]
    lines += [f"| {name} (reference) | – | " + " | ".join(_cell(ref, k) for k, _ in columns) + " |"
              for name, ref in references.items()]
    return lines


def markdown(summary: dict[str, float], meta: dict, figures: list[str],
             references: dict[str, dict[str, float]]) -> str:
    """Table 1's columns for this run beside the references, the secondary metrics, the timing and the figures;
    an open-loop run gets the open-loop columns."""
    seeds = f"{len(meta['seeds'])} seeds ({', '.join(map(str, meta['seeds']))}); mean ± std over evaluation seeds"
    simulated = meta.get("simulated_seeds", meta["seeds"])
    if len(simulated) < len(meta["seeds"]):
        seeds = (f"seed {simulated[0]} only: the policy is deterministic (its plans ignore the seed), so the "
                 f"requested seeds ({', '.join(map(str, meta['seeds']))}) would repeat one rollout")
    warnings = [f"> **Warning:** {w}." for w in meta.get("warnings", [])]
    warnings += [""] if warnings else []
    if meta.get("mode") == "open_loop":
        lines = [f"# Open-loop evaluation: {meta['policy']} on {meta['dataset']} / {meta['split']}", "", *warnings,
                 f"{meta['num_windows']} unperturbed windows (every {meta['sample_stride']}th frame) x {seeds}. "
                 f"Checkpoint: `{meta['ckpt']}`.", "", *_rows(summary, meta, references, OPEN_LOOP)]
        return "\n".join(lines) + "\n"
    lines = [f"# Closed-loop evaluation: {meta['policy']} on {meta['dataset']} / {meta['split']}", "", *warnings,
             f"{meta['num_scenes']} scenes x {seeds}. Checkpoint: `{meta['ckpt']}`.", "",
             *_rows(summary, meta, references, TABLE1), "", *_uncertainty_note(summary),
             "| " + " | ".join(label for k, label in SECONDARY if k in summary) + " |",
             "|" + "---|" * sum(k in summary for k, _ in SECONDARY),
             "| " + " | ".join(_cell(summary, k) for k, _ in SECONDARY if k in summary) + " |", "",
             f"Off-road is `{meta['offroad']}` for this dataset. Speed: {meta['scene_steps_per_s']:.1f} scene-steps/s, "
             f"{100 * meta['simulator_share']:.1f} % of the wall time outside the policy.", "",
             *_nuplan_rows(summary, meta, references)]
    lines += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def summary_line(report: dict) -> str:
    """One line for the terminal: the run's Table 1 (or open-loop) columns, and the first reference's."""
    columns = OPEN_LOOP if report.get("mode") == "open_loop" else TABLE1
    def values(summary: dict) -> str:
        text = ", ".join(f"{label} {summary[key]:.2f}" for key, label in columns if key in summary)
        for key, label in CLS_LABELS.items():
            if summary.get(key) is not None:
                text += f", {label} {summary[key]:.3f}"
        return text
    where = f"{report['mode']} {report['dataset']}/{report['split']}, {len(report['seeds'])} seed(s)"
    line = f"{report['policy']} ({where}): {values(report)}"
    for name, ref in list(report.get("references", {}).items())[:1]:
        line += f" | {name}: {values(ref)}"
    return line


def _write_csv(table: pd.DataFrame, path: Path) -> None:
    with atomic_path(path) as tmp:
        table.to_csv(tmp, index=False, float_format="%.4f")


def write_report(run_dir: Path, summary: dict[str, float], meta: dict, per_scene: pd.DataFrame | None,
                 figures: list[str], references: dict[str, dict[str, float]] | None = None,
                 reference_per_scene: pd.DataFrame | None = None) -> None:
    """report.json holds the reference policies' summaries under ``references``. With ``per_scene`` (and the
    references' rows, ``reference_per_scene`` with a ``policy`` column), the run's and each reference's summary
    gain their scene-level counts and intervals (``scene_intervals``) and the rows are written beside."""
    references = dict(references or {})
    key = cls_key(meta)
    if per_scene is not None:
        summary = {**summary, **scene_intervals(per_scene), **nuplan_summary(per_scene, key)}
        _write_csv(per_scene, run_dir / "per_scene.csv")
    if reference_per_scene is not None:
        for name, rows in reference_per_scene.groupby("policy"):
            rows = rows.drop(columns="policy")
            references[name] = {**references[name], **scene_intervals(rows), **nuplan_summary(rows, key)}
        _write_csv(reference_per_scene, run_dir / "per_scene_references.csv")
    report = {**summary, **meta, "references": references}
    write_text_atomic(run_dir / "report.json", json.dumps(report, indent=1, sort_keys=True) + "\n")
    write_text_atomic(run_dir / "report.md", markdown(summary, meta, figures, references))

"""What an evaluation writes: report.json (means and std over seeds, and the reference policies' on the same
scenes and seeds), report.md (rows in Table 1's columns, the model's beside the references, the secondary
metrics, figures), per_scene.csv, and the rollouts as a Parquet table. Open-loop reports have the open-loop
columns instead."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.atomic import atomic_path, write_text_atomic
from pipelines.closed_loop.simulator import Rollout

TABLE1 = (("collision_pct", "Collision %"), ("offroad_pct", "Off-road %"), ("discomfort_pct", "Discomfort %"),
          ("l2_m", "L2 m"))
OPEN_LOOP = (("ade_m", "ADE m"), ("fde_m", "FDE m"), ("min_ade_m", "minADE m"), ("min_fde_m", "minFDE m"),
             ("miss_rate", "Miss rate"))
SECONDARY = (("offroad_lateral_pct", "Off-road, 2 m lateral %"), ("offroad_l5kit_pct", "Off-road, l5kit 4 m %"),
             ("offroad_drivable_pct", "Off-road, drivable area 0.3 m %"),
             ("comfort_violation_pct", "Not ego_is_comfortable (nuPlan) %"))


def summarise(per_seed: list[dict[str, float]]) -> dict[str, float]:
    """Mean and (sample) standard deviation over seeds of every metric: ``name`` and ``name_std``."""
    out = {}
    for name in per_seed[0]:
        values = np.array([s[name] for s in per_seed])
        out[name] = float(values.mean())
        out[f"{name}_std"] = float(values.std(ddof=1)) if len(values) > 1 else 0.0
    return out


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


def _cell(summary: dict[str, float], name: str) -> str:
    return f"{summary[name]:.2f} ± {summary[name + '_std']:.2f}" if name in summary else "–"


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
    seeds = f"{len(meta['seeds'])} seeds ({', '.join(map(str, meta['seeds']))}); mean ± std over seeds"
    warnings = [f"> **Warning:** {w}." for w in meta.get("warnings", [])]
    warnings += [""] if warnings else []
    if meta.get("mode") == "open_loop":
        lines = [f"# Open-loop evaluation: {meta['policy']} on {meta['dataset']} / {meta['split']}", "", *warnings,
                 f"{meta['num_windows']} unperturbed windows (every {meta['sample_stride']}th frame) x {seeds}. "
                 f"Checkpoint: `{meta['ckpt']}`.", "", *_rows(summary, meta, references, OPEN_LOOP)]
        return "\n".join(lines) + "\n"
    lines = [f"# Closed-loop evaluation: {meta['policy']} on {meta['dataset']} / {meta['split']}", "", *warnings,
             f"{meta['num_scenes']} scenes x {seeds}. Checkpoint: `{meta['ckpt']}`.", "",
             *_rows(summary, meta, references, TABLE1), "",
             "| " + " | ".join(label for k, label in SECONDARY if k in summary) + " |",
             "|" + "---|" * sum(k in summary for k, _ in SECONDARY),
             "| " + " | ".join(_cell(summary, k) for k, _ in SECONDARY if k in summary) + " |", "",
             f"Off-road is `{meta['offroad']}` for this dataset. Speed: {meta['scene_steps_per_s']:.1f} scene-steps/s, "
             f"{100 * meta['simulator_share']:.1f} % of the wall time outside the policy.", ""]
    lines += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def summary_line(report: dict) -> str:
    """One line for the terminal: the run's Table 1 (or open-loop) columns, and the first reference's."""
    columns = OPEN_LOOP if report.get("mode") == "open_loop" else TABLE1
    def values(summary: dict) -> str:
        return ", ".join(f"{label} {summary[key]:.2f}" for key, label in columns if key in summary)
    where = f"{report['mode']} {report['dataset']}/{report['split']}, {len(report['seeds'])} seed(s)"
    line = f"{report['policy']} ({where}): {values(report)}"
    for name, ref in list(report.get("references", {}).items())[:1]:
        line += f" | {name}: {values(ref)}"
    return line


def write_report(run_dir: Path, summary: dict[str, float], meta: dict, per_scene: pd.DataFrame | None,
                 figures: list[str], references: dict[str, dict[str, float]] | None = None) -> None:
    """report.json holds the reference policies' summaries under ``references``."""
    references = references or {}
    report = {**summary, **meta, "references": references}
    write_text_atomic(run_dir / "report.json", json.dumps(report, indent=1, sort_keys=True) + "\n")
    write_text_atomic(run_dir / "report.md", markdown(summary, meta, figures, references))
    if per_scene is not None:
        with atomic_path(run_dir / "per_scene.csv") as tmp:
            per_scene.to_csv(tmp, index=False, float_format="%.4f")

"""``python -m pipelines.tools.drift EVAL_RUN[=LABEL] ... [--out DIR]``: how closed-loop rollouts leave the logged
path (docs/learning.md's diagnosis): per scene, when the simulated ego first leaves the off-road corridor, its
heading error against the log there, its largest deviation, and its mean speed against the log's. Reads the
``rollouts/`` of ``evaluate.py`` run folders (a model's, and ``policy=constant_velocity``'s to compare), writes
``drift.csv`` and ``drift.png`` (deviation against time, a panel per scene, a line per run) into ``--out`` and
prints one line per run.

The deviation is the off-road metric's own (``distance_to_polyline``: the distance to the logged ego path), so
a scene counts as off-road in the report exactly when it has a ``leave_s`` here (same corridor)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402

from core.atomic import atomic_path, write_text_atomic  # noqa: E402
from core.errors import InputError, one_line_errors  # noqa: E402
from core.geometry import wrap_to_pi  # noqa: E402
from modules.metrics.closed_loop import distance_to_polyline  # noqa: E402
from pipelines.tools.run_labels import labelled_runs  # noqa: E402

MOVING_MPS = 0.5  # a scene whose logged ego averages less is "stopped" in the summary


def read_rollouts(run_dir: Path) -> pd.DataFrame:
    """Every rollout row of an evaluation run folder (all ranks' parts)."""
    parts = sorted((run_dir / "rollouts").glob("part-*.parquet"))
    if not parts:
        raise InputError(f"{run_dir}: no rollouts/part-*.parquet (a closed-loop evaluate.py run folder)")
    return pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)


def path_deviation(points: np.ndarray, log_xy: np.ndarray, log_valid: np.ndarray | None = None) -> np.ndarray:
    """Distances [N] of points [N, 2] to one scene's logged path [F, 2] through its valid vertices (default: all):
    the off-road metric's own distance."""
    valid = np.ones(len(log_xy), bool) if log_valid is None else log_valid
    return distance_to_polyline(torch.from_numpy(np.array(points, np.float64))[None],
                                torch.from_numpy(np.array(log_xy, np.float64))[None],
                                torch.from_numpy(np.array(valid, bool))[None])[0].numpy()


def scene_trace(rows: pd.DataFrame) -> pd.DataFrame:
    """One scene's frames (sorted by step: ``step``, ``time_s``) with the deviation from the logged path (m), the
    heading error against the nearest logged pose (rad) and both speeds (m/s, backward differences)."""
    rows = rows.sort_values("step")
    sim = rows[["sim_x", "sim_y"]].to_numpy(np.float64)
    log = rows[["log_x", "log_y"]].to_numpy(np.float64)
    deviation = path_deviation(sim, log)
    nearest = np.linalg.norm(sim[:, None] - log[None], axis=-1).argmin(axis=1)
    heading_error = wrap_to_pi(rows["sim_yaw"].to_numpy() - rows["log_yaw"].to_numpy()[nearest])
    dt = np.diff(rows["time_s"].to_numpy(), prepend=np.nan)
    speed = {who: np.linalg.norm(np.diff(xy, axis=0, prepend=np.nan), axis=1) / dt
             for who, xy in (("sim", sim), ("log", log))}
    return pd.DataFrame({"step": rows["step"].to_numpy(), "time_s": rows["time_s"].to_numpy(),
                         "deviation_m": deviation, "heading_error_rad": heading_error,
                         "sim_speed_mps": speed["sim"], "log_speed_mps": speed["log"]})


def scene_summary(trace: pd.DataFrame, corridor_m: float) -> dict[str, float]:
    """When the trace first leaves the corridor (NaN: never), the heading error there, its largest deviation
    and its mean speeds."""
    out = trace.index[trace["deviation_m"] > corridor_m]
    first = out[0] if len(out) else None
    return {"leave_s": math.nan if first is None else float(trace.at[first, "time_s"] - trace["time_s"].iloc[0]),
            "heading_error_at_leave_rad": math.nan if first is None else float(trace.at[first, "heading_error_rad"]),
            "max_deviation_m": float(trace["deviation_m"].max()),
            "sim_speed_mps": float(np.nanmean(trace["sim_speed_mps"])),
            "log_speed_mps": float(np.nanmean(trace["log_speed_mps"]))}


Traces = dict[tuple[str, str, int], pd.DataFrame]  # (run label, scene id, seed) -> scene_trace


def drift(runs: dict[str, Path], corridor_m: float = 2.0) -> tuple[pd.DataFrame, Traces]:
    """The per-scene summary of every run (label, scene_id, seed, ...) and each scene's trace."""
    summaries, traces = [], {}
    for label, run_dir in runs.items():
        for (scene_id, seed), rows in read_rollouts(run_dir).groupby(["scene_id", "seed"], sort=True):
            trace = scene_trace(rows)
            traces[label, scene_id, int(seed)] = trace
            summaries.append({"run": label, "scene_id": scene_id, "seed": int(seed),
                              **scene_summary(trace, corridor_m)})
    return pd.DataFrame(summaries), traces


def run_line(label: str, summary: pd.DataFrame) -> str:
    """``LABEL: 7/10 scenes leave the corridor (median 2.4 s, heading error 0.31 rad); moving scenes 4.1 m/s
    against the log's 9.8``."""
    rows = summary[summary["run"] == label]
    left = rows.dropna(subset=["leave_s"])
    moving = rows[rows["log_speed_mps"] > MOVING_MPS]
    where = (f" (median {left['leave_s'].median():.1f} s, |heading error| "
             f"{left['heading_error_at_leave_rad'].abs().median():.2f} rad)") if len(left) else ""
    speeds = (f"; moving scenes {moving['sim_speed_mps'].mean():.1f} m/s against the log's "
              f"{moving['log_speed_mps'].mean():.1f}") if len(moving) else ""
    return f"{label}: {len(left)}/{len(rows)} scenes leave the corridor{where}{speeds}"


def plot_drift(traces: Traces, path: Path, corridor_m: float) -> None:
    """Deviation against time (clipped at 5 corridors), one panel per scene (first seed), one line per run; the
    corridor dashed."""
    scenes = sorted({(s, seed) for _, s, seed in traces})
    first_seed = min(seed for _, seed in scenes)
    scenes = [s for s, seed in scenes if seed == first_seed]
    cols = min(5, len(scenes))
    rows = math.ceil(len(scenes) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False, sharex=True)
    labels = list(dict.fromkeys(label for label, _, _ in traces))
    for ax, scene in zip(axes.flat, scenes, strict=False):
        for label in labels:
            trace = traces.get((label, scene, first_seed))
            if trace is not None:
                ax.plot(trace["time_s"] - trace["time_s"].iloc[0], trace["deviation_m"], label=label)
        ax.axhline(corridor_m, color="grey", linestyle="--", linewidth=0.8)
        ax.set_ylim(0.0, 5 * corridor_m)  # beyond, the scene is lost whatever the number
        ax.set_title(scene, fontsize=8)
    for ax in axes.flat[len(scenes):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    for ax in axes[:, 0]:
        ax.set_ylabel("deviation (m)")
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.drift", description=__doc__)
    parser.add_argument("runs", nargs="+", help="closed-loop evaluate.py run folders, each optionally =LABEL")
    parser.add_argument("--out", type=Path, required=True, help="folder for drift.csv and drift.png")
    parser.add_argument("--corridor", type=float, default=2.0, help="the off-road corridor (m, default 2)")
    args = parser.parse_args()
    runs = labelled_runs(args.runs)
    with one_line_errors():
        summary, traces = drift(runs, args.corridor)
        write_text_atomic(args.out / "drift.csv", summary.to_csv(index=False, float_format="%.3f"))
        plot_drift(traces, args.out / "drift.png", args.corridor)
    for label in runs:
        print(run_line(label, summary))
    print(args.out)


if __name__ == "__main__":
    main()

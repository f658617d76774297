"""What a ring-road run writes: the rollouts as Parquet, the paper's 2 x 2 figure of closed-loop paths (plus
one for plain BC), and the radius-error table as JSON and Markdown."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from torch import Tensor  # noqa: E402

PAPER_PANELS = ("bc_perturb", "urban_driver", "ccil", "physvarmix")  # the appendix figure's (a)-(d)
COLUMNS = (
    ("mean_abs_error", "mean abs(r - R) (m)"),
    ("max_abs_error", "max abs(r - R) (m)"),
    ("pct_beyond_threshold", "% steps abs(r - R) > {threshold:g} m"),
    ("final_abs_error", "final abs(r - R) (m)"),
)


def rollouts_table(rollouts: Mapping[str, Tensor]) -> pd.DataFrame:
    """Long table: one row per (method, repetition, step) with the pose; step 0 is the starting pose."""
    frames = []
    for method, poses in rollouts.items():
        reps, steps, _ = poses.shape
        values = poses.double().numpy()
        frames.append(pd.DataFrame({
            "method": method,
            "repetition": np.repeat(np.arange(reps), steps),
            "step": np.tile(np.arange(steps), reps),
            "x": values[..., 0].ravel(), "y": values[..., 1].ravel(), "yaw": values[..., 2].ravel(),
        }))
    return pd.concat(frames, ignore_index=True)


def _draw(ax: plt.Axes, poses: Tensor, radius: float, title: str) -> None:
    circle = np.linspace(0.0, 2 * np.pi, 400)
    label = f"ideal circle r = {radius:g} m"
    ax.plot(radius * np.cos(circle), radius * np.sin(circle), "k--", lw=1.0, label=label)
    for path in poses.double().numpy():
        ax.plot(path[:, 0], path[:, 1], lw=0.6, alpha=0.5)
    start = poses[:, 0].double().numpy()
    ax.scatter(start[:, 0], start[:, 1], s=6, c="k", zorder=3, label="start")
    ax.set_title(title)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def paths_figure(rollouts: Mapping[str, Tensor], labels: Mapping[str, str], methods: tuple[str, ...],
                 radius: float, path: Path) -> None:
    """Closed-loop paths over the ideal circle, one panel per method, two per row."""
    shown = [m for m in methods if m in rollouts]
    if not shown:  # a run of other methods only
        return
    rows, cols = (len(shown) + 1) // 2, min(2, len(shown))
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 5.5 * rows), squeeze=False)
    for ax, method in zip(axes.flat, shown, strict=False):
        _draw(ax, rollouts[method], radius, labels[method])
    for ax in axes.flat[len(shown):]:
        ax.axis("off")
    axes.flat[0].legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def markdown_table(results: Mapping[str, Mapping], threshold: float) -> str:
    """Mean +/- std over repetitions per metric, one row per method, plus the training time."""
    header = ["method", *(title.format(threshold=threshold) for _, title in COLUMNS), "train (s)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for result in results.values():
        metrics = result["metrics"]
        cells = [f"{metrics[key]['mean']:.2f} ± {metrics[key]['std']:.2f}" for key, _ in COLUMNS]
        lines.append("| " + " | ".join([result["label"], *cells, f"{result['train_seconds']:.0f}"]) + " |")
    return "\n".join(lines)


def write_outputs(run_dir: Path, rollouts: Mapping[str, Tensor], results: Mapping[str, Mapping],
                  summary: Mapping, discussion: str) -> None:
    """rollouts.parquet, ring_road.png (2 x 2), ring_road_bc.png, results.json and report.md in run_dir."""
    labels = {method: result["label"] for method, result in results.items()}
    radius, threshold = summary["evaluation"]["radius"], summary["evaluation"]["threshold"]
    rollouts_table(rollouts).to_parquet(run_dir / "rollouts.parquet", index=False)
    paths_figure(rollouts, labels, PAPER_PANELS, radius, run_dir / "ring_road.png")
    paths_figure(rollouts, labels, ("bc",), radius, run_dir / "ring_road_bc.png")
    (run_dir / "results.json").write_text(json.dumps({**summary, "methods": results}, indent=2) + "\n")
    evaluation = summary["evaluation"]
    report = [
        "# Ring-road experiment",
        "",
        f"Closed loop: {evaluation['repetitions']} repetitions x {evaluation['steps']} steps from seeded "
        f"random starts on the r = {radius:g} m circle (seed {evaluation['seed']}); every method trained "
        f"{summary['train_steps']} iterations on the same expert stream (seed {summary['seed']}). "
        "Mean +/- std over repetitions.",
        "",
        markdown_table(results, threshold),
        "",
        discussion,
        "",
        f"Wall time of the run: {summary['wall_seconds']:.0f} s ({summary['threads']} torch threads). "
        "Figures: `ring_road.png` (BC-perturb, UrbanDriver, CCIL, PhysVarMix), `ring_road_bc.png` (BC); "
        "rollouts: `rollouts.parquet`; resolved config: `config.yaml`.",
    ]
    (run_dir / "report.md").write_text("\n".join(report) + "\n")


WHY = (
    "Why the augmentation matters: on the expert's own states the nearest-circle-point input is always (0, 0), "
    "so a model trained there alone (BC, or PhysVarMix with methods.physvarmix.data.perturb=null) never sees how "
    "to get back to the circle; off it, it continues the curvature of its own history and nothing pulls the "
    "radius back. The perturbed histories (BC-perturb's, which PhysVarMix now trains on as the paper trains it) "
    "show those states with targets that lead back. PhysVarMix then stays near the road but oscillates around "
    "the circle: its executed pose is the MPC's tracking of the predicted one, and over 10 training seeds "
    "driving through the MPC costs 0.34-0.55 m of mean error, with its step at 0.1 s (the table's, the default) "
    "or 0.2 s and its penalty weights as configured or 0 (docs/ring-road.md, \"The MPC question, by experiment\")."
)
SYMMETRY = (
    "The deterministic methods drive (up to rounding) the same path from every start, rotated: the ring and "
    "every input are rotation-invariant, so their std over repetitions is ~0 (PhysVarMix executes its top "
    "mode's mean, so it is deterministic too). Variation between training seeds is the spread that matters "
    "(docs/ring-road.md)."
)


def _verdict(results: Mapping[str, Mapping], ours: str, other: str, threshold: float) -> str:
    """'PhysVarMix beats / does not beat / only partly beats <other> (... vs ...)' over the table's columns."""
    mine, theirs = results[ours]["metrics"], results[other]["metrics"]
    better = [mine[key]["mean"] <= theirs[key]["mean"] for key, _ in COLUMNS]
    verdict = "beats" if all(better) else "does not beat" if not any(better) else "only partly beats"
    compared = "; ".join(f"{title.format(threshold=threshold)} {mine[key]['mean']:.2f} vs {theirs[key]['mean']:.2f}"
                         for key, title in COLUMNS)
    return f"In this run {results[ours]['label']} {verdict} {results[other]['label']} ({compared})."


def discussion(results: Mapping[str, Mapping], radius: float, threshold: float) -> str:
    """The measured ranking and PhysVarMix's verdicts against BC-perturb and BC, with the reasons that do not
    depend on the numbers."""
    mean = {m: r["metrics"]["mean_abs_error"]["mean"] for m, r in results.items()}
    ranking = ", ".join(f"{results[m]['label']} {mean[m]:.2f} m" for m in sorted(mean, key=mean.get))
    lines = ["## Discussion", "", f"Ranked by mean abs(r - {radius:g}): {ranking}.", ""]
    verdicts = [_verdict(results, "physvarmix", other, threshold)
                for other in ("bc_perturb", "bc") if "physvarmix" in results and other in results]
    if verdicts:
        lines += [*verdicts, "", WHY, ""]
    return "\n".join([*lines, SYMMETRY])

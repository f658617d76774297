"""``python -m pipelines.tools.curves RUN[=LABEL] ... --out FIG.png``: validation curves of training runs side by
side (the figure of docs/learning.md): val ADE, minADE and loss against steps, read from each run's CSV log
(``logger=csv``: ``<run>/csv/version_*/metrics.csv``)."""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from core.atomic import atomic_path  # noqa: E402
from core.errors import InputError, one_line_errors  # noqa: E402
from pipelines.tools.run_labels import labelled_runs  # noqa: E402

PANELS = (("val/ade", "val ADE (m)"), ("val/min_ade", "val minADE (m)"), ("val/loss", "val loss"))


def validation_curves(run_dir: Path) -> pd.DataFrame:
    """One row per validation of the run: its step and every val/ column."""
    logs = sorted(run_dir.glob("csv/version_*/metrics.csv"))
    if not logs:
        raise InputError(f"{run_dir}: no csv/version_*/metrics.csv (train with logger=csv)")
    metrics = pd.read_csv(logs[-1])
    return metrics.dropna(subset=["val/ade"])[["step", *[c for c in metrics.columns if c.startswith("val/")]]]


def plot_curves(runs: dict[str, Path], out: Path, reference_ade: float | None = None) -> None:
    """The panels of PANELS, one line per run; ``reference_ade`` (e.g. constant velocity's) as a dashed line."""
    fig, axes = plt.subplots(1, len(PANELS), figsize=(5 * len(PANELS), 3.8))
    for label, run_dir in runs.items():
        curves = validation_curves(run_dir)
        for ax, (column, _) in zip(axes, PANELS, strict=True):
            ax.plot(curves["step"], curves[column], marker="o", label=label)
    for ax, (_, title) in zip(axes, PANELS, strict=True):
        ax.set_xlabel("training step")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    if reference_ade is not None:
        for ax in axes[:2]:
            ax.axhline(reference_ade, color="k", linestyle="--", linewidth=1, label="constant velocity ADE")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.curves", description=__doc__)
    parser.add_argument("runs", nargs="+", help="training run folders, each optionally =LABEL")
    parser.add_argument("--out", type=Path, required=True, help="the figure to write (.png)")
    parser.add_argument("--reference-ade", type=float, default=None, help="a dashed reference line (m)")
    args = parser.parse_args()
    with one_line_errors():
        plot_curves(labelled_runs(args.runs), args.out, args.reference_ade)
    print(args.out)


if __name__ == "__main__":
    main()

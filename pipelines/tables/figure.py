"""The figure of a results table (``table1.png`` / ``table2.png`` beside the Markdown, written by
``python -m pipelines.tables``): one panel per metric, a bar per row in the table's order with its std over seeds
as an error bar, so the rows that stand out (and the spread that makes the others level) are visible at a glance."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from core.atomic import atomic_path  # noqa: E402


def plot_rows(rows: list[dict], metrics: tuple[tuple[str, str], ...], out: Path) -> None:
    """``rows`` with ``label``, ``runs`` and ``cells`` (metric -> (mean, std) or None), as the tables' ``summarise``
    return them; rows without runs are drawn empty and labelled so."""
    labels = [r["label"] + ("" if r["runs"] else " (no runs)") for r in rows]
    y = np.arange(len(rows))
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 0.38 * len(rows) + 1.6), sharey=True)
    for ax, (key, name) in zip(np.atleast_1d(axes), metrics, strict=True):
        cells = [r["cells"][key] for r in rows]
        means = np.array([c[0] if c else np.nan for c in cells])
        stds = np.array([c[1] if c else 0.0 for c in cells])
        ax.barh(y, means, xerr=stds, color="tab:blue", alpha=0.75, error_kw={"capsize": 3})
        ax.set_title(name)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y, labels)
    axes[0].invert_yaxis()
    fig.tight_layout()
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)

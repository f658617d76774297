"""The validation metrics of a training run as one CSV in its run folder (see MetricsCSV)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import lightning as L

from core.atomic import write_text_atomic


class MetricsCSV(L.Callback):
    """``<run>/metrics.csv``: a row per validation, its ``step`` and every ``val/*`` metric (rank 0 only).

    The file is rewritten whole and atomically at each validation, so a killed run never leaves half a row. A run
    that resumes (or starts afresh) in the folder first drops the rows beyond its starting step: they come from a
    run that stopped before its next checkpoint and are validated again, so every step has one row.
    """

    def __init__(self, path: str) -> None:
        self.path = Path(path)

    def rows(self) -> list[dict[str, str]]:
        if not self.path.is_file():
            return []
        with self.path.open(newline="") as f:
            return list(csv.DictReader(f))

    def write(self, rows: list[dict]) -> None:
        columns = ["step", *sorted({k for row in rows for k in row} - {"step"})]
        text = io.StringIO()
        writer = csv.DictWriter(text, columns, restval="", lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        write_text_atomic(self.path, text.getvalue())

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero and self.path.is_file():  # global_step is restored by now
            self.write([row for row in self.rows() if int(row["step"]) <= trainer.global_step])

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        metrics = {k: float(v) for k, v in sorted(trainer.callback_metrics.items())
                   if k.startswith("val/") and v.numel() == 1}
        kept = [row for row in self.rows() if int(row["step"]) != trainer.global_step]
        self.write([*kept, {"step": trainer.global_step, **metrics}])

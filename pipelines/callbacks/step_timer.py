"""Step timing for ``make gpu-check`` (see StepTimer)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import lightning as L
import torch


class StepTimer(L.Callback):
    """The wall time of every training step (device-synchronised, data loading excluded), written to ``out`` as
    a JSON list at the end of training: what ``make gpu-check`` reports."""

    def __init__(self, out: str) -> None:
        self.out, self.times = Path(out), []

    def _sync(self, trainer) -> None:
        if trainer.strategy.root_device.type == "cuda":
            torch.cuda.synchronize()

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._sync(trainer)
        self.start = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._sync(trainer)
        self.times.append(time.perf_counter() - self.start)

    def on_train_end(self, trainer, pl_module) -> None:
        self.out.write_text(json.dumps(self.times))

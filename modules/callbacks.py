"""Lightning callbacks of the training platform."""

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


class ReplicaCheck(L.Callback):
    """At the end of training every rank writes a checksum of its weights and the samples it saw.

    DDP keeps replicas identical only if every rank took the same optimiser steps on gradients reduced over
    the same number of batches; this makes that checkable (and the sample ids show the data split).
    """

    def __init__(self, out_dir: str):
        self.out_dir = Path(out_dir)
        self.seen: list[str] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if "sample_id" in batch:
            self.seen += [str(x) for x in batch["sample_id"]]

    def on_train_end(self, trainer, pl_module) -> None:
        with torch.no_grad():
            flat = torch.cat([p.detach().double().flatten() for p in pl_module.parameters()])
        self.out_dir.mkdir(parents=True, exist_ok=True)
        record = {"rank": trainer.global_rank, "world_size": trainer.world_size, "global_step": trainer.global_step,
                  "weights_sum": flat.sum().item(), "weights_abs_sum": flat.abs().sum().item(), "samples": self.seen,
                  "precision": trainer.precision, "strategy": type(trainer.strategy).__name__,
                  "gradient_clip_val": trainer.gradient_clip_val,
                  "cluster": type(getattr(trainer.strategy, "cluster_environment", None)).__name__}
        (self.out_dir / f"replica_rank{trainer.global_rank}.json").write_text(json.dumps(record))

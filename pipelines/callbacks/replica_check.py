"""The DDP replica check of training (see ReplicaCheck)."""

from __future__ import annotations

import json
from pathlib import Path

import lightning as L
import torch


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

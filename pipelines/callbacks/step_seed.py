"""Global random state derived from the step: a resumed run draws what the uninterrupted run drew.

Training draws from the global generators (dropout, ego dropout, the latent and NMS sampling noise) and so do
validation, the BEV callback and the DataLoader when it makes an iterator. A checkpoint taken after validation and
reloaded would resume those streams at another point than the uninterrupted run reaches them (a resume makes a new
iterator; what runs between the checkpoint and the next step differs), so the weights drift apart by 1e-4 within a
few steps. Seeding Python's, numpy's and torch's generators at the start of every training batch from (run seed,
rank, global step, micro-batch) makes each step's draws a function of where it is, on every rank and after any
interruption; the data order and perturbation noise have their own seeded generators (datamodules/shard_dataset.py).
"""

from __future__ import annotations

import random

import lightning as L
import numpy as np
import torch


def step_seed(seed: int, rank: int, step: int, micro_batch: int) -> int:
    """A 32-bit seed for one training batch, mixed by numpy's SeedSequence (neighbouring steps get unrelated
    streams)."""
    return int(np.random.SeedSequence([seed, rank, step, micro_batch]).generate_state(1)[0])


class StepSeed(L.Callback):
    def __init__(self, seed: int) -> None:
        self.seed = seed

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch, batch_idx: int) -> None:
        value = step_seed(self.seed, trainer.global_rank, trainer.global_step,
                          batch_idx % max(1, trainer.accumulate_grad_batches))
        random.seed(value)
        np.random.seed(value)
        torch.manual_seed(value)  # the CUDA generators too

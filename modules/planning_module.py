"""What every trained policy's LightningModule shares (PhysVarMix and the Table 1 baselines): AdamW with a per-step
warm-up + cosine learning-rate factor, the optimiser settings checked up front, non-finite steps skipped and
counted, the open-loop validation metrics (ADE, FDE, minADE, minFDE, miss rate, Brier-minFDE), and the policy
name written into every checkpoint (``load_checkpoint`` builds the module of that name)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import lightning as L
import torch

from core.errors import InputError
from modules.metrics.open_loop import OpenLoopMetrics

# The checkpoint key naming the module that wrote it; a checkpoint without it is PhysVarMix's (written before it).
POLICY_KEY = "policy"


# How a model plans in closed loop (``PlanningModule.planning``): a forward pass of the newest frame, or
# incrementally over its causal window (each frame encoded once into a cache, ``observe`` then ``step``).
ONE_FRAME, CAUSAL_WINDOW = "one_frame", "causal_window"


class PlanningModule(L.LightningModule):
    """A subclass sets ``policy`` (its name in checkpoints, reports and ``evaluate.py``; declaring it registers the
    module, pipelines/registry.py), ``planning`` where its model plans over the causal window, builds
    ``self.model`` and implements ``_step(batch, stage) -> (loss, output)``: the loss and an output with
    ``trajectories`` [B, S, T, >=2] and ``probs`` [B, S] (most probable first), scored against
    ``batch["target"]``."""

    policy: ClassVar[str]
    planning: ClassVar[str] = ONE_FRAME

    def __init__(self, optim: Mapping[str, Any], max_nonfinite_in_a_row: int = 20) -> None:
        super().__init__()
        check_optim(optim)
        self.optim = dict(optim)
        self.max_nonfinite_in_a_row = max_nonfinite_in_a_row
        self.nonfinite_total = 0
        self.nonfinite_in_a_row = 0
        self.loaded_step: int | None = None  # set by on_load_checkpoint
        self.open_loop = OpenLoopMetrics()

    def _step(self, batch: Mapping[str, torch.Tensor], stage: str) -> tuple[torch.Tensor, Any]:
        raise NotImplementedError

    def log_terms(self, terms: Mapping[str, torch.Tensor], stage: str, batch: Mapping[str, torch.Tensor]) -> None:
        """Every loss term as ``<stage>/<name>``."""
        self.log_dict({f"{stage}/{name}": value for name, value in terms.items()},
                      batch_size=batch["frame_mask"].shape[0])

    def training_step(self, batch: Mapping[str, torch.Tensor], batch_idx: int) -> torch.Tensor | None:
        """A non-finite loss skips the step (returning None: no backward, no optimiser step) and is counted
        (``count_step``)."""
        loss, _ = self._step(batch, "train")
        finite = self.finite_everywhere(loss)
        self.count_step(finite, batch, batch_idx)
        return loss if finite else None

    def finite_everywhere(self, loss: torch.Tensor) -> bool:
        """Whether the loss is finite on every rank: every rank must skip together, since one rank without a
        backward pass would hang DDP's all-reduce."""
        finite = bool(torch.isfinite(loss))
        if self._trainer is not None and self.trainer.world_size > 1:
            finite = self.trainer.strategy.reduce_boolean_decision(finite, all=True)
        return finite

    def count_step(self, finite: bool, batch: Mapping[str, torch.Tensor], batch_idx: int) -> None:
        """Counts a skipped (non-finite) step; ``max_nonfinite_in_a_row`` of them in a row stop the run with a
        clear message."""
        self.nonfinite_total += not finite
        self.nonfinite_in_a_row = 0 if finite else self.nonfinite_in_a_row + 1
        self.log("train/nonfinite_steps", float(self.nonfinite_total), batch_size=batch["frame_mask"].shape[0])
        if self.nonfinite_in_a_row >= self.max_nonfinite_in_a_row:
            raise FloatingPointError(f"{self.nonfinite_in_a_row} training steps in a row had a non-finite loss "
                                     f"(the last at batch {batch_idx}): lower optim.lr or check the data")

    def validation_step(self, batch: Mapping[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        loss, output = self._step(batch, "val")
        self.open_loop.update(output.trajectories, output.probs, batch["target"], batch["target_mask"])
        return loss

    def on_validation_epoch_end(self) -> None:
        """Open-loop metrics of the whole validation pass (reduced over DDP ranks by torchmetrics)."""
        self.log_dict({f"val/{name}": value for name, value in self.open_loop.compute().items()})
        self.open_loop.reset()

    def configure_optimizers(self) -> dict[str, Any]:
        """AdamW with a per-step learning-rate factor: linear warm-up over ``warmup_steps``, then constant or a
        cosine decay to ``min_lr_ratio`` x lr at the run's last step (``schedule``)."""
        optimizer = torch.optim.AdamW(
            self.parameters(), lr=self.optim["lr"], weight_decay=self.optim["weight_decay"]
        )
        total = self.trainer.estimated_stepping_batches if self._trainer is not None else 1
        factor = lr_factor(self.optim.get("schedule", "constant"), int(self.optim.get("warmup_steps", 0)),
                           int(total), float(self.optim.get("min_lr_ratio", 0.0)))
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[POLICY_KEY] = self.policy

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Keep the loaded checkpoint's optimiser step (``loaded_step``; None for a module not loaded from one),
        read from the load itself, so evaluation's report says how long the model trained without a second
        read of the file."""
        self.loaded_step = int(checkpoint["global_step"])


SCHEDULES = ("constant", "cosine")


def check_optim(optim: Mapping[str, Any]) -> None:
    """The optimiser settings (``model.optim``) a run can train with, checked before anything starts: a bad
    value is a one-line error naming the setting, not AdamW's traceback at the first step."""
    def number(key: str, default: float, ok: Callable[[float], bool], want: str) -> None:
        value = optim.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or not ok(value):
            raise InputError(f"model.optim.{key} must be {want}, got {value!r}")

    number("lr", float("nan"), lambda v: v > 0, "a positive number")
    number("weight_decay", 0.0, lambda v: v >= 0, "a number >= 0")
    number("warmup_steps", 0, lambda v: v >= 0 and v == int(v), "a whole number >= 0")
    number("min_lr_ratio", 0.0, lambda v: 0 <= v <= 1, "a number from 0 to 1")
    if optim.get("schedule", "constant") not in SCHEDULES:
        raise InputError(f"model.optim.schedule must be one of {SCHEDULES}, got {optim.get('schedule')!r}")


def lr_factor(schedule: str, warmup_steps: int, total_steps: int, min_ratio: float) -> Callable[[int], float]:
    """The learning-rate multiplier of optimiser step ``step`` (0-based)."""
    if schedule not in SCHEDULES:
        raise InputError(f"model.optim.schedule must be one of {SCHEDULES}, got {schedule!r}")

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        if schedule == "constant" or total_steps <= warmup_steps:
            return 1.0
        progress = min(1.0, (step - warmup_steps) / (total_steps - warmup_steps))
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor

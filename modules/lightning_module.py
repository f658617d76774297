"""LightningModule: the PhysVarMix model, its loss and AdamW; logs every loss term per stage and the open-loop
metrics (ADE, FDE, minADE, minFDE, miss rate, Brier-minFDE) of validation."""

from __future__ import annotations

import math
import pickle
import re
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import lightning as L
import torch

from modules.batch import PhysVarMixBatch, select_targets
from modules.losses import PhysVarMixLoss
from modules.metrics.open_loop import OpenLoopMetrics
from modules.physvarmix import PhysVarMix, PhysVarMixOutput
from pipelines.errors import InputError


class PhysVarMixModule(L.LightningModule):
    """Built from the model config (conf/model/physvarmix.yaml), e.g. by Hydra's `instantiate`: `loss` and
    `optim` are this module's, every other section goes to `PhysVarMix`."""

    def __init__(self, loss: Mapping[str, Any], optim: Mapping[str, Any], max_nonfinite_in_a_row: int = 20,
                 **model: Mapping[str, Any]) -> None:
        super().__init__()
        check_optim(optim)
        self.save_hyperparameters()
        self.model = PhysVarMix(**model)
        self.criterion = PhysVarMixLoss(**loss)
        self.optim = dict(optim)
        self.max_nonfinite_in_a_row = max_nonfinite_in_a_row
        self.nonfinite_total = 0
        self.nonfinite_in_a_row = 0
        self.open_loop = OpenLoopMetrics()

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> PhysVarMixOutput:
        return self.model(batch, generator)

    def _step(self, batch: PhysVarMixBatch, stage: str) -> tuple[torch.Tensor, PhysVarMixOutput]:
        output = self.model(batch)
        target, target_mask, _ = select_targets(batch, self.model.per_position)
        terms = self.criterion(output, target, target_mask)
        batch_size = batch["frame_mask"].shape[0]
        self.log_dict({f"{stage}/{name}": value for name, value in terms.items()}, batch_size=batch_size)
        return terms["loss"], output

    def training_step(self, batch: PhysVarMixBatch, batch_idx: int) -> torch.Tensor | None:
        """A non-finite loss skips the step (returning None: no backward, no optimiser step) and is counted;
        ``max_nonfinite_in_a_row`` of them in a row stop the run with a clear message."""
        loss, _ = self._step(batch, "train")
        finite = bool(torch.isfinite(loss))
        if self._trainer is not None and self.trainer.world_size > 1:
            # Every rank must skip together: one rank without a backward pass would hang DDP's all-reduce.
            finite = self.trainer.strategy.reduce_boolean_decision(finite, all=True)
        self.nonfinite_total += not finite
        self.nonfinite_in_a_row = 0 if finite else self.nonfinite_in_a_row + 1
        self.log("train/nonfinite_steps", float(self.nonfinite_total), batch_size=batch["frame_mask"].shape[0])
        if self.nonfinite_in_a_row >= self.max_nonfinite_in_a_row:
            raise FloatingPointError(f"{self.nonfinite_in_a_row} training steps in a row had a non-finite loss "
                                     f"(the last at batch {batch_idx}): lower optim.lr or check the data")
        return loss if finite else None

    def validation_step(self, batch: PhysVarMixBatch, batch_idx: int) -> torch.Tensor:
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


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The contents of a train.py checkpoint, read safely: ``weights_only`` unpickling admits tensors and plain
    data only (all a checkpoint of ours holds: Lightning's loop and callback states, the model's hyper-parameters
    as plain dicts), so a pickle that would run code is refused before anything of it runs. A missing, truncated,
    foreign or refused file is a one-line ``InputError`` naming it. Evaluation (``load_checkpoint``) and training's
    resume (``train.resume_from``) both read checkpoints through here."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint not found: {path}")
    try:
        with warnings.catch_warnings():  # a legacy (non-zip) pickle: torch warns about its protocol, then refuses
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # whatever the file holds: say which file, not a traceback
        raise InputError(f"{path}: not a PhysVarMix checkpoint ({_load_failure(err)})") from None
    if not isinstance(checkpoint, dict) or not {"state_dict", "hyper_parameters", "global_step"} <= checkpoint.keys():
        raise InputError(f"{path}: not a PhysVarMix checkpoint (no state_dict, hyper_parameters and global_step: "
                         "not written by train.py)")
    return checkpoint


def _load_failure(err: Exception) -> str:
    """Why torch.load failed, in a few words."""
    first_line = f"{type(err).__name__}: {(str(err).splitlines() or ['(empty file)'])[0].split('. ')[0]}"
    if isinstance(err, pickle.UnpicklingError):
        found = re.search(r"(?:unsupported|Unsupported global:) GLOBAL (\S+)", str(err))
        what = f" ({found.group(1)})" if found else ""
        return f"it holds objects other than tensors and plain data{what}, refused unread: loading them could run code"
    if isinstance(err, EOFError | RuntimeError):
        return f"truncated or corrupt: {first_line}"
    return first_line


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> PhysVarMixModule:
    """A train.py checkpoint the user points to, checked by ``read_checkpoint`` (a missing, foreign or unsafe file
    is a one-line error naming it) and loaded by Lightning with ``weights_only`` too."""
    read_checkpoint(path)
    try:
        return PhysVarMixModule.load_from_checkpoint(path, map_location=map_location, weights_only=True)
    except Exception as err:  # e.g. the weights of another architecture
        raise InputError(f"{path}: not a PhysVarMix checkpoint ({type(err).__name__}: {err})") from None

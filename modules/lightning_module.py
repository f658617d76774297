"""LightningModule: the PhysVarMix model and its loss (the optimiser, the schedule and the validation metrics are
``modules.planning_module.PlanningModule``'s, shared with the baselines); checkpoints read safely (loaded as the
module that wrote them by ``pipelines.registry.load_checkpoint``)."""

from __future__ import annotations

import pickle
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from core.errors import InputError
from modules.batch import PhysVarMixBatch, select_targets
from modules.losses import PhysVarMixLoss
from modules.physvarmix import PhysVarMix, PhysVarMixOutput
from modules.planning_module import CAUSAL_WINDOW, SCHEDULES, PlanningModule, check_optim, lr_factor

__all__ = ["SCHEDULES", "PhysVarMixModule", "check_optim", "lr_factor", "read_checkpoint"]


class PhysVarMixModule(PlanningModule):
    """Built from the model config (conf/model/physvarmix.yaml), e.g. by Hydra's `instantiate`: `loss` and
    `optim` are this module's, every other section goes to `PhysVarMix`. The optimiser, its schedule, the
    non-finite step skipping and the validation metrics are `PlanningModule`'s."""

    policy = "physvarmix"
    planning = CAUSAL_WINDOW

    def __init__(self, loss: Mapping[str, Any], optim: Mapping[str, Any], max_nonfinite_in_a_row: int = 20,
                 **model: Mapping[str, Any]) -> None:
        super().__init__(optim, max_nonfinite_in_a_row)
        self.save_hyperparameters()
        self.model = PhysVarMix(**model)
        self.criterion = PhysVarMixLoss(**loss)

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> PhysVarMixOutput:
        return self.model(batch, generator)

    def _step(self, batch: PhysVarMixBatch, stage: str) -> tuple[torch.Tensor, PhysVarMixOutput]:
        output = self.model(batch)
        target, target_mask, _ = select_targets(batch, self.model.per_position)
        terms = self.criterion(output, target, target_mask)
        self.log_terms(terms, stage, batch)
        return terms["loss"], output


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The contents of a train.py checkpoint, read safely: ``weights_only`` unpickling admits tensors and plain
    data only (all a checkpoint of ours holds: Lightning's loop and callback states, the model's hyper-parameters
    as plain dicts), so a pickle that would run code is refused before anything of it runs. A missing, truncated,
    foreign or refused file is a one-line ``InputError`` naming it. Evaluation (``load_checkpoint``) and training's
    resume (``pipelines.resume.resume_from``) both read checkpoints through here."""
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

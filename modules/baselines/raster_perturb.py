"""Raster-perturb (l5kit's rasterised planner; Table 1's Lyft row, docs/baselines.md): behaviour cloning of one
future trajectory from the BEV raster of the current frame (``pipelines/raster.py``, ``model.inputs.raster``),
with BC-perturb's ego perturbation and kinematic refit (``model.inputs.ego_perturb``, the datamodule's).

The raster [B, C, H, W] goes through a ResNet (``modules/resnet.py``; ResNet-50 at paper size, randomly
initialised) and one linear layer (l5kit's ``fc``) to T x (x, y, yaw), read out in BC-perturb's per-step units
(``step_scale``) and trained with its L1 (``normalised_l1``): the module is BC-perturb's with another model.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import torch
from torch import nn

from core.contract import InputSpec
from core.errors import InputError
from modules.baselines.bc_perturb import BCPerturbModule, TrajectoryOutput, step_scale
from modules.batch import PhysVarMixBatch
from modules.planning_module import PlanningModule
from modules.resnet import ResNet


class RasterPerturb(nn.Module):
    """Raster -> ResNet -> Linear -> T x 3, scaled per step. The raster's channel count is its config's."""

    title: ClassVar[str] = "Raster-perturb"

    def __init__(self, inputs: Mapping[str, Any], backbone: Mapping[str, Any], head: Mapping[str, Any]) -> None:
        super().__init__()
        self.inputs = InputSpec(**inputs)
        self.raster = self.inputs.raster
        if self.raster is None or self.inputs.causal_len != 1:
            raise InputError(f"{self.title} sees the raster of one frame: model.inputs.raster must be set and "
                             f"model.inputs.causal_len 1, got raster {self.inputs.raster}, causal_len "
                             f"{self.inputs.causal_len}")
        self.backbone = ResNet(self.raster.num_channels, backbone["blocks"], backbone["width"])
        steps = self.inputs.future_steps
        self.head = nn.Linear(self.backbone.out_features, steps * 3)
        self.register_buffer("scale", step_scale(steps, head["xy_scale_per_step"]), persistent=False)

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> TrajectoryOutput:
        """``batch["raster"]`` [B, C, H, W] (uint8 0 / 1) -> one trajectory per row."""
        raster = batch["raster"]
        expected = (self.raster.num_channels, self.raster.size_px, self.raster.size_px)
        if tuple(raster.shape[1:]) != expected:
            raise InputError(f"{self.title} expects rasters of shape {expected}, got {tuple(raster.shape[1:])}")
        h = self.backbone(raster.to(self.head.weight.dtype))
        trajectory = self.head(h).view(len(h), -1, 3) * self.scale
        return TrajectoryOutput(trajectory[:, None], trajectory.new_ones(len(h), 1))


class RasterPerturbModule(BCPerturbModule):
    """Built from conf/model/raster_perturb.yaml: ``inputs`` (with ``raster``), ``backbone`` (the ResNet's
    ``blocks`` per stage and stem ``width``) and ``head`` build the model; ``loss`` and ``optim`` and the training
    step are BC-perturb's."""

    policy = "raster_perturb"

    def __init__(self, inputs: Mapping[str, Any], backbone: Mapping[str, Any], head: Mapping[str, Any],
                 loss: Mapping[str, Any], optim: Mapping[str, Any], max_nonfinite_in_a_row: int = 20) -> None:
        PlanningModule.__init__(self, optim, max_nonfinite_in_a_row)  # BC-perturb's model is not built
        # named explicitly: Lightning finds a subclass's arguments by its __init__'s super() call, which this lacks
        self.save_hyperparameters({"inputs": inputs, "backbone": backbone, "head": head, "loss": loss, "optim": optim,
                                   "max_nonfinite_in_a_row": max_nonfinite_in_a_row})
        self.model = RasterPerturb(inputs, backbone, head)
        self.register_buffer("loss_weights", torch.tensor(loss["weights"], dtype=torch.float32), persistent=False)

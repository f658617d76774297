"""CCIL (Guo et al., *CCIL: Context-conditioned imitation learning for urban driving*, RSS 2023;
docs/baselines.md): the model PhysVarMix builds on. The ego-perturbed goal-oriented frame with the goal as the
only ego input (the datamodule's, ``model.inputs``, as PhysVarMix's), the scene encoder per causal frame and the
causal transformer (``CausalPlanner``, the same classes as PhysVarMix's), trained per position (every frame of
the window predicts its own future); one trajectory read out by an MLP from the hidden state (the newest at
inference), smoothed by the batched differentiable LQR on the chain of integrators (``modules/lqr.py``) from the
ego's current state, and an L1 loss of the smoothed trajectory to the target.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from modules.baselines.bc_perturb import step_scale
from modules.batch import PhysVarMixBatch, select_targets
from modules.causal_network import CausalPlanner
from modules.losses import position_loss, yaw_loss
from modules.lqr import LQRSmoother
from modules.planning_module import CAUSAL_WINDOW, PlanningModule
from modules.precision import float32, full_precision
from modules.scene_encoder import MLP


@dataclass
class CCILOutput:
    """One trajectory per prediction row (N = B, or B * L in per-position training)."""

    references: Tensor  # [N, T, 3] the head's (x, y, yaw) before the smoother
    states: Tensor  # [N, T, 9] the LQR's states (x, y, psi and their derivatives in the sample frame)
    row_mask: Tensor  # bool [N]; False for rows of padded frames

    @property
    def trajectories(self) -> Tensor:
        """The smoothed (x, y, yaw) [N, 1, T, 3]."""
        return self.states[:, None, :, :3]

    @property
    def probs(self) -> Tensor:
        return self.states.new_ones(len(self.states), 1)


class CCIL(CausalPlanner):
    """``CausalPlanner`` (scene encoder, causal network, aggregation, embedding cache) -> MLP (Linear, LayerNorm,
    ReLU, Linear) -> T x (x, y, yaw) in units of ``head.xy_scale_per_step`` per step -> LQR from x0."""

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 causal: Mapping[str, Any], head: Mapping[str, Any], lqr: Mapping[str, Any]) -> None:
        super().__init__(inputs, transformer, encoder, causal)
        steps = self.inputs.future_steps
        self.head = MLP(self.transformer.d_model, head["hidden_dim"], steps * 3)
        self.register_buffer("scale", step_scale(steps, head["xy_scale_per_step"]), persistent=False)
        self.lqr = LQRSmoother(**lqr)

    def decode(self, h: Tensor, x0: Tensor, row_mask: Tensor, generator: torch.Generator | None = None,
               lanes: tuple[Tensor, Tensor] | None = None) -> CCILOutput:
        """Context h [N, d], current states x0 [N, 9] (``ego_state0``'s convention) -> the reference and its LQR
        smoothing, in float32 with autocast off (the LQR solves in float64 inside)."""
        reference = float32(self.head(h)).view(len(h), -1, 3) * self.scale
        with full_precision(reference):
            states = self.lqr.smooth(reference, float32(x0))
        return CCILOutput(reference, states, row_mask)


class CCILModule(PlanningModule):
    """Built from conf/model/ccil.yaml: ``inputs``, ``transformer``, ``encoder``, ``causal``, ``head``, ``lqr``
    build the model; ``loss.yaw_weight`` weights the yaw L1 against the position L1; ``optim`` is
    `PlanningModule`'s (shared with PhysVarMix)."""

    policy = "ccil"
    planning = CAUSAL_WINDOW

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 causal: Mapping[str, Any], head: Mapping[str, Any], lqr: Mapping[str, Any], loss: Mapping[str, Any],
                 optim: Mapping[str, Any], max_nonfinite_in_a_row: int = 20) -> None:
        super().__init__(optim, max_nonfinite_in_a_row)
        self.save_hyperparameters()
        self.model = CCIL(inputs, transformer, encoder, causal, head, lqr)
        self.yaw_weight = float(loss["yaw_weight"])

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> CCILOutput:
        return self.model(batch, generator)

    def _step(self, batch: PhysVarMixBatch, stage: str) -> tuple[Tensor, CCILOutput]:
        """L1 of the smoothed trajectory to every row's own target: PhysVarMix's L_pos (|dx| + |dy|) and L_yaw,
        over the valid steps of the valid rows (per position in training: every frame of the window)."""
        output = self.model(batch)
        target, target_mask, _ = select_targets(batch, self.model.per_position)
        steps = target_mask & output.row_mask[:, None]
        terms = {"pos": position_loss(output.trajectories, target, steps),
                 "yaw": yaw_loss(output.trajectories, target, steps)}
        terms["loss"] = terms["pos"] + self.yaw_weight * terms["yaw"]
        self.log_terms(terms, stage, batch)
        return terms["loss"], output

"""BC-perturb (l5kit's vectorised open-loop planner, UrbanDriver's paper's "BC-perturb"; docs/baselines.md):
behaviour cloning of one future trajectory from the current frame, on PhysVarMix's scene encoder.

The newest frame (in the perturbed ego's own frame: ``model.inputs.frame: ego``) goes through the
``SceneEncoder``; its ego token through an MLP gives the future (x, y, yaw) of every step. Positions are read out
in units of a scale that grows with the step (l5kit's target normalisation) and the loss is l5kit's L1 in those
units. The perturbation and its kinematic refit are the datamodule's (``model.inputs.ego_perturb``), so the model
is plain behaviour cloning; it sees no ego state (``ego_mode: position`` in the ego's frame is a constant).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from core.contract import InputSpec
from core.errors import InputError
from modules.batch import SCENE_KEYS, PhysVarMixBatch
from modules.losses import normalised_l1
from modules.planning_module import PlanningModule
from modules.scene_encoder import MLP, SceneEncoder, TransformerSpec


@dataclass
class TrajectoryOutput:
    """One trajectory per row, as the open-loop metrics and the policies read a model's output."""

    trajectories: Tensor  # [B, 1, T, 3] (x, y, yaw) in the sample frame
    probs: Tensor  # [B, 1] ones


def step_scale(steps: int, xy_scale_per_step: Sequence[float]) -> Tensor:
    """[T, 3]: the units of a head's (x, y, yaw) read-out per step: step t's x and y in t x ``xy_scale_per_step``
    (l5kit's target normalisation, linear in the step), yaw in radians."""
    scale = torch.ones(steps, 3)
    scale[:, :2] = torch.arange(1, steps + 1)[:, None] * torch.tensor(xy_scale_per_step, dtype=torch.float32)
    return scale


class BCPerturb(nn.Module):
    """Scene encoder -> ego token -> MLP (Linear, LayerNorm, ReLU, Linear) -> T x 3, scaled per step."""

    title: ClassVar[str] = "BC-perturb"  # the model's name in messages

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 head: Mapping[str, Any]) -> None:
        super().__init__()
        self.inputs = InputSpec(**inputs)
        self.check_inputs()
        self.transformer = TransformerSpec(**transformer)
        self.scene_encoder = SceneEncoder.from_spec(self.transformer, self.inputs, **encoder)
        steps = self.inputs.future_steps
        self.head = MLP(self.transformer.d_model, head["hidden_dim"], steps * 3)
        self.register_buffer("scale", step_scale(steps, head["xy_scale_per_step"]), persistent=False)

    def check_inputs(self) -> None:
        """What the model needs of ``model.inputs`` (a subclass that reads a window overrides it)."""
        if self.inputs.causal_len != 1:
            raise InputError(f"{self.title} sees one frame: model.inputs.causal_len must be 1, got "
                             f"{self.inputs.causal_len}")

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> TrajectoryOutput:
        """The newest frame of the batch (scene keys [B, L, ...]) -> its trajectory."""
        return self.read_out(self.encode(batch, generator))

    def encode(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> Tensor:
        """The newest frame's ego token [B, d]."""
        frame = {key: batch[key][:, -1] for key in SCENE_KEYS}
        return self.scene_encoder(**frame, generator=generator)

    def read_out(self, h: Tensor) -> TrajectoryOutput:
        """Ego tokens [B, d] -> one trajectory each, scaled per step."""
        trajectory = self.head(h).view(len(h), -1, 3) * self.scale
        return TrajectoryOutput(trajectory[:, None], trajectory.new_ones(len(h), 1))


class BCPerturbModule(PlanningModule):
    """Built from conf/model/bc_perturb.yaml: ``inputs``, ``transformer``, ``encoder``, ``head`` build the model,
    ``loss.weights`` weight the (x, y, yaw) L1, ``optim`` is `PlanningModule`'s (shared with PhysVarMix)."""

    policy = "bc_perturb"
    model_class: ClassVar[type[BCPerturb]] = BCPerturb

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 head: Mapping[str, Any], loss: Mapping[str, Any], optim: Mapping[str, Any],
                 max_nonfinite_in_a_row: int = 20) -> None:
        super().__init__(optim, max_nonfinite_in_a_row)
        self.save_hyperparameters()
        self.model = self.model_class(inputs, transformer, encoder, head)
        self.register_buffer("loss_weights", torch.tensor(loss["weights"], dtype=torch.float32), persistent=False)

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> TrajectoryOutput:
        return self.model(batch, generator)

    def _step(self, batch: PhysVarMixBatch, stage: str) -> tuple[Tensor, TrajectoryOutput]:
        output = self.model(batch)
        terms = self.imitation_terms(output, batch)
        self.log_terms(terms, stage, batch)
        return terms["loss"], output

    def imitation_terms(self, output: TrajectoryOutput, batch: PhysVarMixBatch) -> dict[str, Tensor]:
        """``loss``: l5kit's L1 of (x, y, yaw) in the head's units; ``displacement_m``: the mean position error (m)
        over the valid steps."""
        trajectory, target, mask = output.trajectories[:, 0], batch["target"], batch["target_mask"]
        loss = normalised_l1(trajectory, target, mask, self.model.scale, self.loss_weights)
        valid = mask.to(trajectory.dtype)
        displacement = ((trajectory[..., :2] - target[..., :2]).norm(dim=-1) * valid).sum() / valid.sum().clamp_min(1)
        return {"loss": loss, "displacement_m": displacement}

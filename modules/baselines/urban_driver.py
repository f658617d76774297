"""UrbanDriver (Scheel et al. 2021, l5kit's ``VectorizedUnrollModel``; docs/baselines.md): BC-perturb's model
(``SceneEncoder`` -> ego token -> MLP -> T x (x, y, yaw)) trained closed loop. Each training window is driven by the
model itself through the differentiable simulator of ``modules/baselines/unroll.py`` (every frame re-expressed in
the ego pose the model's earlier plans reached), and the loss is BC-perturb's L1 of every frame's plan to its logged
future seen from there, discounted by ``loss.discount`` per unroll step. There is no ego perturbation: the unroll's
own drift is what takes the model off the log. In closed loop it is BC-perturb's policy (one frame, one plan).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor

from core.errors import InputError
from modules.baselines.bc_perturb import BCPerturb, BCPerturbModule, TrajectoryOutput
from modules.baselines.unroll import FEATURE_DIMS, Unroll, discounts, unroll
from modules.batch import PhysVarMixBatch
from modules.losses import normalised_l1


class UrbanDriver(BCPerturb):
    """BC-perturb's network; ``unroll`` drives it through a batch's window (``model.inputs.causal_len`` frames one
    plan step apart), ``forward`` plans from the newest frame alone (validation's open-loop metrics, closed loop)."""

    title = "UrbanDriver"

    def check_inputs(self) -> None:
        """The unroll re-expresses the features it knows (``unroll.LAYOUT``) in the ego's frame, whose ego input is
        a constant, and needs every frame's own future; the unroll replaces the ego perturbation."""
        spec = self.inputs
        wanted = {"frame": "ego", "ego_mode": "position", "frame_targets": True,
                  "agent_feat_dim": FEATURE_DIMS["agents"], "lane_feat_dim": FEATURE_DIMS["lanes"],
                  "cross_feat_dim": FEATURE_DIMS["crosswalks"]}
        for key, value in wanted.items():
            if getattr(spec, key) != value:
                raise InputError(f"{self.title} unrolls in the ego's frame: model.inputs.{key} must be {value}, got "
                                 f"{getattr(spec, key)!r}")
        if (spec.ego_perturb or {}).get("prob", 0.0) > 0:
            raise InputError(f"{self.title}: the unroll replaces the ego perturbation: model.inputs.ego_perturb must "
                             f"be off, got {dict(spec.ego_perturb)}")
        if spec.causal_len < 1:
            raise InputError(f"{self.title}: model.inputs.causal_len (the unroll's frames) must be >= 1, got "
                             f"{spec.causal_len}")

    def plan(self, frame: Mapping[str, Tensor]) -> Tensor:
        """One frame's scene inputs (SCENE_KEYS [B, ...]) -> its trajectory [B, T, 3]."""
        return self.read_out(self.scene_encoder(**frame)).trajectories[:, 0]

    def unroll(self, batch: PhysVarMixBatch, detach: bool = False) -> Unroll:
        """The model driven through the batch's window (``modules.baselines.unroll.unroll``)."""
        return unroll(self.plan, batch, detach)


class UrbanDriverModule(BCPerturbModule):
    """Built from conf/model/urban_driver.yaml as BC-perturb's module; ``loss`` adds ``discount`` (0.8 per unroll
    step) and ``detach_unroll`` (True: no back-propagation through time, l5kit's example config; False: BPTT)."""

    policy = "urban_driver"
    model_class = UrbanDriver

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 head: Mapping[str, Any], loss: Mapping[str, Any], optim: Mapping[str, Any],
                 max_nonfinite_in_a_row: int = 20) -> None:
        super().__init__(inputs, transformer, encoder, head, loss, optim, max_nonfinite_in_a_row)
        self.discount = float(loss["discount"])
        if not 0.0 < self.discount <= 1.0:
            raise InputError(f"model.loss.discount must be in (0, 1], got {self.discount!r}")
        self.detach_unroll = bool(loss["detach_unroll"])

    def on_fit_start(self) -> None:
        """The unroll composes frame u's plan step with the logged pose of frame u + 1: the window's frames must be
        one plan step apart (``causal_interval`` = the shards' frames per future step)."""
        features = getattr(self.trainer.datamodule, "input_spec", None)
        if features is not None and features.causal_interval != features.future_stride:
            raise InputError(f"{self.model.title} steps one plan step per window frame: model.inputs.causal_interval "
                             f"must be {features.future_stride} (frames per future step), got "
                             f"{features.causal_interval}")

    def _step(self, batch: PhysVarMixBatch, stage: str) -> tuple[Tensor, TrajectoryOutput | Unroll]:
        """The unroll's loss; in validation the output is the newest logged frame's plan (the open-loop metrics'),
        in training the unroll itself."""
        rolled = self.model.unroll(batch, self.detach_unroll)
        terms = self.unroll_terms(rolled, batch["frame_mask"])
        self.log_terms(terms, stage, batch)
        return terms["loss"], rolled if stage == "train" else self.model(batch)

    def unroll_terms(self, rolled: Unroll, frame_mask: Tensor) -> dict[str, Tensor]:
        """``loss``: BC-perturb's L1 over every valid step of every frame, frame u's steps weighted by discount ** u
        (u counted from the first valid frame), averaged over the weighted steps; ``displacement_m``: the mean
        position error over those steps (unweighted); ``drift_m``: the mean distance of the driven ego from the log
        over the frames after the first."""
        weight = discounts(frame_mask, self.discount)
        loss = normalised_l1(rolled.trajectories.flatten(0, 1), rolled.targets.flatten(0, 1),
                             rolled.target_mask.flatten(0, 1), self.model.scale, self.loss_weights, weight.flatten())
        valid = (rolled.target_mask & frame_mask[..., None]).to(loss.dtype)
        error = (rolled.trajectories[..., :2] - rolled.targets[..., :2]).norm(dim=-1)
        driven = frame_mask[:, 1:] & frame_mask[:, :-1]
        drift = (rolled.poses[:, 1:, :2].norm(dim=-1) * driven).sum() / driven.sum().clamp_min(1)
        return {"loss": loss, "displacement_m": (error * valid).sum() / valid.sum().clamp_min(1),
                "drift_m": drift}


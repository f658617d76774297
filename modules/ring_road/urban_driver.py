"""UrbanDriver on the ring road: BC's policy, trained closed loop. Each step it unrolls itself through the
differentiable ring simulator for the data's future horizon (features rebuilt in its own predicted frame every
step) and back-propagates the discounted L1 to the expert future through the whole unroll."""

from __future__ import annotations

from torch import Tensor

from core.geometry import to_frame
from modules.ring_road.bc import BCPolicy
from modules.ring_road.loss import pose_l1
from modules.ring_road.unroll import unroll


class UrbanDriverRingPolicy(BCPolicy):
    def __init__(
        self,
        history_steps: int,
        hidden_dim: int,
        num_layers: int,
        lr: float,
        weight_decay: float,
        discount: float,
    ) -> None:
        super().__init__(history_steps, hidden_dim, num_layers, lr, weight_decay)
        self.discount = discount

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        history, future = batch["history"], batch["future"]
        poses = unroll(self.act, history, batch["radius"], future.shape[1])
        frame = history[:, -1]  # L1 in the start frame, as UrbanDriver's loss is in the initial ego frame
        loss = pose_l1(to_frame(poses, frame), to_frame(future, frame), self.discount)
        self.log_terms({"loss": loss}, history.shape[0])
        return loss

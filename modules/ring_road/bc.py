"""Behaviour cloning on the ring road: the agent-frame features through the policy MLP predict the next pose
in the agent frame, L1 to the data's next pose. BC-perturb is this module trained on the datamodule's
perturbed histories (whose targets steer back to the circle), so both share every line of code."""

from __future__ import annotations

import torch
from torch import Tensor

from core.geometry import from_frame, to_frame
from modules.ring_road.features import agent_feature_dim, agent_features
from modules.ring_road.loss import pose_l1
from modules.ring_road.policy import PolicyMLP, RingPolicy


class BCPolicy(RingPolicy):
    def __init__(
        self, history_steps: int, hidden_dim: int, num_layers: int, lr: float, weight_decay: float
    ) -> None:
        super().__init__(lr, weight_decay)
        self.net = PolicyMLP(agent_feature_dim(history_steps), hidden_dim, 3, num_layers)

    def forward(self, history: Tensor, radius: Tensor) -> Tensor:
        """The next pose [B, 3] in the current agent frame."""
        return self.net(agent_features(history, radius))

    def act(self, history: Tensor, radius: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return from_frame(self(history, radius)[:, None], history[:, -1])[:, 0]

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        target = to_frame(batch["future"][:, :1], batch["history"][:, -1])
        loss = pose_l1(self(batch["history"], batch["radius"])[:, None], target)
        self.log_terms({"loss": loss}, batch["radius"].shape[0])
        return loss

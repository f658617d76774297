"""CCIL on the ring road: no ego state at all. For each history pose, the nearest circle point in a frame
whose origin is that pose plus Gaussian noise (training only) and whose x-axis points at the circle centre;
the policy MLP predicts the next pose in the newest pose's frame. The noise makes the next pose predictable
only from where the circle is, which is what keeps CCIL on the road."""

from __future__ import annotations

import torch
from torch import Tensor

from core.geometry import from_frame, to_frame
from modules.ring_road.features import ccil_feature_dim, ccil_features
from modules.ring_road.loss import pose_l1
from modules.ring_road.policy import PolicyMLP, RingPolicy


class CCILRingPolicy(RingPolicy):
    def __init__(
        self,
        history_steps: int,
        hidden_dim: int,
        num_layers: int,
        origin_std: float,
        lr: float,
        weight_decay: float,
    ) -> None:
        super().__init__(lr, weight_decay)
        self.origin_std = origin_std
        self.net = PolicyMLP(ccil_feature_dim(history_steps), hidden_dim, 3, num_layers)

    def forward(self, history: Tensor, radius: Tensor, origin_noise: Tensor) -> tuple[Tensor, Tensor]:
        """(next pose [B, 3] in the newest frame, that frame [B, 3])."""
        features, frame = ccil_features(history, radius, origin_noise)
        return self.net(features), frame

    def act(self, history: Tensor, radius: Tensor, generator: torch.Generator | None = None) -> Tensor:
        local, frame = self(history, radius, torch.zeros_like(history[..., :2]))
        return from_frame(local[:, None], frame)[:, 0]

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        history = batch["history"]
        noise = self.origin_std * torch.randn_like(history[..., :2])  # redrawn for every sample read
        local, frame = self(history, batch["radius"], noise)
        loss = pose_l1(local[:, None], to_frame(batch["future"][:, :1], frame))
        self.log_terms({"loss": loss}, history.shape[0])
        return loss

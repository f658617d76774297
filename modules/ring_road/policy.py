"""What every ring-road method shares: the policy MLP and a LightningModule base whose `act` maps a world pose
history to the next world pose (the `unroll.PoseStep` contract), so one simulator evaluates them all."""

from __future__ import annotations

from abc import ABC, abstractmethod

import lightning as L
import torch
from torch import Tensor, nn


class PolicyMLP(nn.Sequential):
    """num_layers x (Linear, LayerNorm, ReLU), then a Linear read-out: the network of every baseline and the
    PhysVarMix encoder, so the methods differ in inputs and training, not capacity."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, num_layers: int = 2) -> None:
        layers: list[nn.Module] = []
        for index in range(num_layers):
            width = in_dim if index == 0 else hidden_dim
            layers += [nn.Linear(width, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU()]
        super().__init__(*layers, nn.Linear(hidden_dim, out_dim))


class RingPolicy(L.LightningModule, ABC):
    """Base of the ring-road LightningModules: AdamW and the world-frame `act` used in closed loop."""

    def __init__(self, lr: float, weight_decay: float) -> None:
        super().__init__()
        self.save_hyperparameters()  # collects the subclass constructors' arguments too (CSV logger)
        self.lr, self.weight_decay = lr, weight_decay

    @abstractmethod
    def act(self, history: Tensor, radius: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """World pose history [B, H, 3] (oldest first), circle radius [B] -> the next world pose [B, 3];
        `generator` drives any sampling at inference."""

    def log_terms(self, terms: dict[str, Tensor], batch_size: int) -> None:
        self.log_dict({f"train/{name}": value for name, value in terms.items()}, batch_size=batch_size)

    def configure_optimizers(self) -> dict:
        """AdamW with a cosine decay to zero over the run: the targets are small (yaw steps of 0.01-0.1 rad)
        and a constant rate leaves Adam's step noise in them, which the closed loop then integrates."""
        optimizer = torch.optim.AdamW(self.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=self.trainer.max_steps)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

"""Expert data of the ring-road toy: an endless, seeded stream of batches of states at random angles on
circles of random radius, each with the expert's pose history and next poses (world frame, oldest first).

With `perturb` set, a share of the histories drift off the circle (ChauffeurNet-style, for BC-perturb) and
their future is refit by pure pursuit so that it steers back; the perturbation is redrawn for every batch.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import lightning as L
import torch
from torch import Tensor
from torch.utils.data import DataLoader, IterableDataset

from modules.ring_road.ring import drift_off_circle, expert_poses, recovery_path


@dataclass(frozen=True)
class Perturbation:
    """prob: share of perturbed samples; lateral_std (m) and yaw_std (rad): the newest pose's offsets;
    lookahead (m of arc): pure pursuit's look-ahead on the way back."""

    prob: float = 0.5
    lateral_std: float = 0.5
    yaw_std: float = math.pi / 6
    lookahead: float = 10.0


class ExpertStream(IterableDataset):
    """Yields {"history" [B, H, 3], "future" [B, F, 3], "radius" [B]} forever, from its own generator."""

    def __init__(
        self,
        batch_size: int,
        history_steps: int,
        future_steps: int,
        radius_range: tuple[float, float],
        seed: int,
        perturbation: Perturbation | None,
    ) -> None:
        super().__init__()
        self.batch_size, self.history_steps, self.future_steps = batch_size, history_steps, future_steps
        self.radius_range, self.seed, self.perturbation = radius_range, seed, perturbation

    def __iter__(self) -> Iterator[dict[str, Tensor]]:
        # Perturbations draw from their own generator, so every method gets the same expert states, batch by batch.
        states = torch.Generator().manual_seed(self.seed)
        perturbations = torch.Generator().manual_seed(self.seed + 1)
        while True:
            yield self.sample(states, perturbations)

    def sample(self, states: torch.Generator, perturbations: torch.Generator) -> dict[str, Tensor]:
        low, high = self.radius_range
        radius = low + (high - low) * torch.rand(self.batch_size, generator=states)
        angle = 2 * math.pi * torch.rand(self.batch_size, generator=states)
        history = expert_poses(radius, angle, torch.arange(1 - self.history_steps, 1.0))
        future = expert_poses(radius, angle, torch.arange(1.0, self.future_steps + 1))
        if self.perturbation is not None:
            history, future = self.perturb(history, future, radius, perturbations)
        return {"history": history, "future": future, "radius": radius}

    def perturb(
        self, history: Tensor, future: Tensor, radius: Tensor, generator: torch.Generator
    ) -> tuple[Tensor, Tensor]:
        p = self.perturbation
        chosen = torch.rand(self.batch_size, generator=generator) < p.prob
        lateral = p.lateral_std * torch.randn(self.batch_size, generator=generator)
        yaw = p.yaw_std * torch.randn(self.batch_size, generator=generator)
        drifted = drift_off_circle(history, lateral, yaw)
        recovery = recovery_path(drifted[:, -1], radius, self.future_steps, p.lookahead)
        chosen = chosen[:, None, None]
        return torch.where(chosen, drifted, history), torch.where(chosen, recovery, future)


class RingRoadDataModule(L.LightningDataModule):
    """Training data only: the ring-road methods are evaluated in closed loop, not on held-out samples."""

    def __init__(
        self,
        batch_size: int,
        history_steps: int,
        future_steps: int,
        radius_min: float,
        radius_max: float,
        seed: int,
        perturb: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.stream = ExpertStream(
            batch_size, history_steps, future_steps, (radius_min, radius_max), seed,
            Perturbation(**perturb) if perturb is not None else None,
        )

    def train_dataloader(self) -> DataLoader:
        return DataLoader(self.stream, batch_size=None)

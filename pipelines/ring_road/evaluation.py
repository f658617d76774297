"""Closed-loop evaluation (appendix): every policy is unrolled from the same seeded random starting points on
the evaluation circle, with the expert's history behind each, and scored by how far it leaves the circle."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from modules.ring_road.ring import expert_poses
from modules.ring_road.unroll import PoseStep, unroll


def start_histories(radius: float, repetitions: int, history_steps: int, seed: int) -> Tensor:
    """Expert histories [R, H, 3] ending at `repetitions` seeded random angles on the circle."""
    angle = 2 * math.pi * torch.rand(repetitions, generator=torch.Generator().manual_seed(seed))
    radii = torch.full((repetitions,), float(radius))
    return expert_poses(radii, angle, torch.arange(1 - history_steps, 1.0))


@torch.no_grad()
def closed_loop(policy: PoseStep, history: Tensor, radius: float, steps: int) -> Tensor:
    """Poses [R, steps + 1, 3]: the starting pose, then the policy's own `steps` poses."""
    radii = torch.full(history.shape[:1], float(radius))
    return torch.cat([history[:, -1:], unroll(policy, history, radii, steps)], dim=1)


def radius_errors(poses: Tensor, radius: float, threshold: float) -> dict[str, Tensor]:
    """Per repetition [R], over the driven steps 1..: mean and max |r - radius|, the percentage of steps with
    |r - radius| > threshold, and |r - radius| at the last step."""
    error = (poses[:, 1:, :2].norm(dim=-1) - radius).abs()
    return {
        "mean_abs_error": error.mean(dim=1),
        "max_abs_error": error.amax(dim=1),
        "pct_beyond_threshold": 100.0 * (error > threshold).double().mean(dim=1),
        "final_abs_error": error[:, -1],
    }


def summarize(errors: dict[str, Tensor]) -> dict[str, dict[str, float]]:
    """Mean and standard deviation over repetitions of each metric."""
    return {name: {"mean": values.double().mean().item(), "std": values.double().std().item()}
            for name, values in errors.items()}

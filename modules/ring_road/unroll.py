"""The ring-road simulator: a policy drives itself, its predicted poses feeding its own history. The same
unroll trains UrbanDriver (differentiable, back-propagated through) and evaluates every method."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

# (world pose history [B, H, 3] oldest first, circle radius [B]) -> the next world pose [B, 3]
Policy = Callable[[Tensor, Tensor], Tensor]


def slide(history: Tensor, pose: Tensor) -> Tensor:
    """Append the newest pose [B, 3] and drop the OLDEST one, keeping the window length."""
    return torch.cat([history[:, 1:], pose[:, None]], dim=1)


def unroll(policy: Policy, history: Tensor, radius: Tensor, steps: int) -> Tensor:
    """Poses [B, steps, 3] the policy drives from `history`, each step conditioned on its own outputs."""
    poses = []
    for _ in range(steps):
        pose = policy(history, radius)
        history = slide(history, pose)
        poses.append(pose)
    return torch.stack(poses, dim=1)

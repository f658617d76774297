"""The ring-road unroll: a policy drives itself, its predicted poses feeding its own history. It is a model part
because UrbanDriver trains through it (differentiable, back-propagated through); the closed-loop evaluation
(``pipelines/ring_road/evaluation.py``) drives every method with the same unroll."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

# (world pose history [B, H, 3] oldest first, circle radius [B]) -> the next world pose [B, 3]
PoseStep = Callable[[Tensor, Tensor], Tensor]


def slide(history: Tensor, pose: Tensor) -> Tensor:
    """Append the newest pose [B, 3] and drop the OLDEST one, keeping the window length."""
    return torch.cat([history[:, 1:], pose[:, None]], dim=1)


def unroll(policy: PoseStep, history: Tensor, radius: Tensor, steps: int) -> Tensor:
    """Poses [B, steps, 3] the policy drives from `history`, each step conditioned on its own outputs."""
    poses = []
    for _ in range(steps):
        pose = policy(history, radius)
        history = slide(history, pose)
        poses.append(pose)
    return torch.stack(poses, dim=1)

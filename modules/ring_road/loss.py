"""L1 pose error shared by the deterministic ring-road policies (BC, BC-perturb, UrbanDriver, CCIL)."""

from __future__ import annotations

import torch
from torch import Tensor

from core.geometry import wrap_angle


def pose_l1(prediction: Tensor, target: Tensor, discount: float = 1.0) -> Tensor:
    """|dx| + |dy| + |d yaw| (wrapped) per step of [B, N, 3] poses, averaged with weights discount^t over the
    N steps (UrbanDriver's discounted unroll loss; a single step for BC) and over the batch."""
    error = (prediction[..., :2] - target[..., :2]).abs().sum(dim=-1)
    error = error + wrap_angle(prediction[..., 2] - target[..., 2]).abs()
    weights = discount ** torch.arange(error.shape[1], dtype=error.dtype, device=error.device)
    return (error * weights).sum(dim=1).mean() / weights.sum()

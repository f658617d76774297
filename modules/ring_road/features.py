"""The two input representations of the ring-road policies, built from a world-frame pose history [B, H, 3]
(oldest first) by one function each, so training and closed-loop simulation see exactly the same features."""

from __future__ import annotations

import torch
from torch import Tensor

from core.geometry import points_to_frame, to_frame
from modules.ring_road.ring import nearest_circle_point


def agent_feature_dim(history_steps: int) -> int:
    return 3 * history_steps + 2


def agent_features(history: Tensor, radius: Tensor) -> Tensor:
    """BC / UrbanDriver / PhysVarMix input [B, 3H + 2] (32 for H = 10): the history poses in the current
    agent frame (origin at the newest pose, x-axis along its heading), then the circle point nearest to the
    newest pose in that frame. On expert data that point is always (0, 0): the covariate shift of the toy."""
    frame = history[:, -1]
    nearest = points_to_frame(nearest_circle_point(history[:, -1:, :2], radius), frame)[:, 0]
    return torch.cat([to_frame(history, frame).flatten(1), nearest], dim=-1)


def ccil_feature_dim(history_steps: int) -> int:
    return 2 * history_steps


def ccil_frames(history: Tensor, origin_noise: Tensor) -> Tensor:
    """CCIL's per-pose frames [B, H, 3]: origin at the pose plus `origin_noise` [B, H, 2], x-axis pointing at
    the circle centre (the toy's goal point)."""
    origin = history[..., :2] + origin_noise
    heading = torch.atan2(-origin[..., 1], -origin[..., 0])
    return torch.cat([origin, heading[..., None]], dim=-1)


def ccil_features(history: Tensor, radius: Tensor, origin_noise: Tensor) -> tuple[Tensor, Tensor]:
    """CCIL input [B, 2H]: for each history pose, its nearest circle point in that pose's own frame; no ego
    state. Also returns the newest pose's frame [B, 3], in which CCIL predicts the next pose."""
    frames = ccil_frames(history, origin_noise)
    nearest = nearest_circle_point(history[..., :2], radius)
    local = points_to_frame(nearest.flatten(0, 1)[:, None], frames.flatten(0, 1))[:, 0]
    return local.reshape(history.shape[0], -1), frames[:, -1]

"""Rigid 2-D transforms and angle wrapping: one home for the model, the feature builder, the simulator, the
policies and the ring road, in the ground package both layers stand on.

Two wraps on purpose: ``wrap_angle`` (torch, atan2, in (-pi, pi]) for the model and the ring road, and
``wrap_to_pi`` (numpy, modulo, in [-pi, pi)) for the numpy pipelines; they differ in the last bits, and the
shards, rollouts and checkpoints are defined by the one each side uses.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def wrap_angle(angle: Tensor) -> Tensor:
    """Angles (or angle differences) in (-pi, pi]."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def points_to_frame(xy: Tensor, frame: Tensor) -> Tensor:
    """World points [B, N, 2] expressed in the frame (origin x, y and x-axis direction yaw) [B, 3]."""
    cos, sin = torch.cos(frame[:, None, 2]), torch.sin(frame[:, None, 2])
    dx, dy = xy[..., 0] - frame[:, None, 0], xy[..., 1] - frame[:, None, 1]
    return torch.stack([dx * cos + dy * sin, -dx * sin + dy * cos], dim=-1)


def to_frame(poses: Tensor, frame: Tensor) -> Tensor:
    """World poses [B, N, 3] expressed in the frame [B, 3]."""
    yaw = wrap_angle(poses[..., 2:] - frame[:, None, 2:])
    return torch.cat([points_to_frame(poses[..., :2], frame), yaw], dim=-1)


def from_frame(poses: Tensor, frame: Tensor) -> Tensor:
    """Inverse of `to_frame`: poses [B, N, 3] in the frame [B, 3] -> world poses."""
    cos, sin = torch.cos(frame[:, None, 2]), torch.sin(frame[:, None, 2])
    x, y = poses[..., 0], poses[..., 1]
    world_x, world_y = frame[:, None, 0] + x * cos - y * sin, frame[:, None, 1] + x * sin + y * cos
    return torch.stack([world_x, world_y, wrap_angle(poses[..., 2] + frame[:, None, 2])], dim=-1)


def wrap_to_pi(angle):
    """Numpy angles in [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def to_frames(points: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """World points (n, ..., 2) into the n frames (origin (n, 2), heading (n,))."""
    c, s = np.cos(heading), np.sin(heading)
    shape = (len(origin),) + (1,) * (points.ndim - 2)
    d = points - origin.reshape(shape + (2,))
    c, s = c.reshape(shape), s.reshape(shape)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def rotate_into_frames(vectors: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """World vectors (n, ..., 2) into the n frames' axes (no translation)."""
    return to_frames(vectors, np.zeros((len(heading), 2)), heading)


def to_world(local: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Points [B, ..., >=2] in the step frames (origin [B, 2], heading [B]) -> world; a third channel is a
    yaw and gets the heading added."""
    c, s = np.cos(heading), np.sin(heading)
    shape = (len(origin),) + (1,) * (local.ndim - 2)
    c, s = c.reshape(shape), s.reshape(shape)
    out = local.astype(np.float64).copy()
    out[..., 0] = origin[:, 0].reshape(shape) + c * local[..., 0] - s * local[..., 1]
    out[..., 1] = origin[:, 1].reshape(shape) + s * local[..., 0] + c * local[..., 1]
    if local.shape[-1] > 2:
        out[..., 2] = local[..., 2] + heading.reshape(shape)
    return out


def body_to_world(vectors: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Body-frame (along, across the heading) vectors [..., 2] at world yaws [...] -> world vectors."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * vectors[..., 0] - s * vectors[..., 1], s * vectors[..., 0] + c * vectors[..., 1]], -1)

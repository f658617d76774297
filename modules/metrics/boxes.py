"""Oriented boxes: corners (torch, and a numpy twin on the same corner table for the rasteriser and the nuPlan
metrics), and a vectorised separating-axis intersection test in torch (shapely's ``intersects`` semantics: boxes
that only touch intersect)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

# A box is [..., 5]: centre x, centre y, yaw, length (along yaw), width.
# Its corners, as signs of the (along, across) half extents: front-left, rear-left, rear-right, front-right, i.e.
# counter-clockwise from front-left (the nuPlan devkit's ``OrientedBox.all_corners`` order). The one corner table of
# the tree: ``box_corners`` (torch) and ``box_corners_np`` (numpy) both read it.
CORNER_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))
_CORNER_SIGNS = torch.tensor(CORNER_SIGNS)


def box_corners(boxes: Tensor) -> Tensor:
    """[..., 5] -> [..., 4, 2] corners, counter-clockwise from front-left (``CORNER_SIGNS``)."""
    half = boxes[..., 3:5, None].transpose(-1, -2) / 2  # [..., 1, 2]
    local = _CORNER_SIGNS.to(boxes) * half
    c, s = torch.cos(boxes[..., 2])[..., None], torch.sin(boxes[..., 2])[..., None]
    x = boxes[..., None, 0] + c * local[..., 0] - s * local[..., 1]
    y = boxes[..., None, 1] + s * local[..., 0] + c * local[..., 1]
    return torch.stack([x, y], dim=-1)


def box_corners_np(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """numpy ``box_corners`` over split columns (broadcast): [..., 4, 2] corners of centre boxes, in the order of
    ``CORNER_SIGNS``. The half extents keep the inputs' dtype (``sign * half`` is exact)."""
    c, s = np.asarray(np.cos(yaw))[..., None], np.asarray(np.sin(yaw))[..., None]
    hl, hw = np.asarray(length) / 2.0, np.asarray(width) / 2.0
    lon = np.stack(np.broadcast_arrays(*(along * hl for along, _ in CORNER_SIGNS)), axis=-1)
    lat = np.stack(np.broadcast_arrays(*(across * hw for _, across in CORNER_SIGNS)), axis=-1)
    cx = np.asarray(x)[..., None] + lon * c - lat * s
    cy = np.asarray(y)[..., None] + lon * s + lat * c
    return np.stack([cx, cy], axis=-1)


def boxes_intersect(a: Tensor, b: Tensor, tolerance: float = 1e-6) -> Tensor:
    """bool [...]: whether box a [..., 5] and box b [..., 5] (broadcast) share any point.

    Two convex polygons are disjoint exactly when the projections on one of their edge normals are
    disjoint; a rectangle has two normals, so four axes decide. Coordinates are made relative to a's
    centre first, so large world coordinates (UTM) lose no precision.
    """
    a, b = torch.broadcast_tensors(a, b)
    centre = a[..., None, :2]
    ca, cb = box_corners(a)[..., :2] - centre, box_corners(b) - centre
    yaws = torch.stack([a[..., 2], a[..., 2] + torch.pi / 2, b[..., 2], b[..., 2] + torch.pi / 2], dim=-1)
    axes = torch.stack([torch.cos(yaws), torch.sin(yaws)], dim=-1)  # [..., 4, 2]
    pa = ca @ axes.transpose(-1, -2)  # [..., 4 corners, 4 axes]
    pb = cb @ axes.transpose(-1, -2)
    separated = (pa.amax(-2) < pb.amin(-2) - tolerance) | (pb.amax(-2) < pa.amin(-2) - tolerance)
    return ~separated.any(dim=-1)


def footprint_boxes(pose: Tensor, length: float, width: float, centre_offset: float) -> Tensor:
    """Boxes [..., 5] of a vehicle whose pose [..., 3] (x, y, yaw) is a reference point ``centre_offset``
    metres behind the box centre (0 for Lyft's centroid poses, 1.461 m for nuPlan's rear axle)."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    x, y = pose[..., 0] + centre_offset * c, pose[..., 1] + centre_offset * s
    size = pose.new_tensor([length, width]).expand(pose.shape[:-1] + (2,))
    return torch.cat([torch.stack([x, y, pose[..., 2]], dim=-1), size], dim=-1)

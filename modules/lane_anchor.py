"""The lane anchor: a trajectory along the lane centreline the ego drives on, at its current speed.

Why (docs/learning.md): an anchor along the ego's own heading turns every plan with the ego, so a heading
error the network cannot see is carried from plan to plan. Along the lane, the anchor's direction comes from
the map the network sees, and the MPC, which starts from the ego's true state, steers an error back.

The lane: among the newest frame's centreline segments within ``max_distance_m`` of the ego and ``max_angle``
of its heading, the one that minimises distance + ``heading_cost_m`` x angle. The anchor starts at the ego's
foot point on it and runs ``speed x t`` along the centreline, straight on along the last segment past the
lane's end. Rows with no such lane are flagged (the head uses the constant-velocity anchor there)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from core.geometry import wrap_angle


def lane_anchor(centrelines: Tensor, lanes_mask: Tensor, x0: Tensor, steps: int, step_s: float,
                max_distance_m: float = 4.0, max_angle: float = math.pi / 3,
                heading_cost_m: float = 4.0) -> tuple[Tensor, Tensor]:
    """Centrelines [N, P, Q, 2] (the frame of x0), lanes_mask bool [N, P], MPC states x0 [N, 9] -> (anchor
    poses [N, steps, 3] (x, y, yaw) ``step_s`` apart, found bool [N]: a lane was chosen)."""
    n, p, q, _ = centrelines.shape
    start, seg = centrelines[:, :, :-1], centrelines[:, :, 1:] - centrelines[:, :, :-1]  # [N, P, Q-1, 2]
    length = seg.norm(dim=-1)
    angle = torch.atan2(seg[..., 1], seg[..., 0])
    pos, psi = x0[:, None, None, :2], x0[:, None, None, 2]
    u = (((pos - start) * seg).sum(-1) / length.square().clamp_min(1e-9)).clamp(0.0, 1.0)
    distance = (start + u[..., None] * seg - pos).norm(dim=-1)
    turn = wrap_angle(angle - psi).abs()
    usable = lanes_mask[:, :, None] & (length > 1e-3) & (distance <= max_distance_m) & (turn <= max_angle)
    cost = torch.where(usable, distance + heading_cost_m * turn, torch.inf).flatten(1)
    best = cost.argmin(dim=1)
    found = torch.isfinite(cost.gather(1, best[:, None]))[:, 0]
    lane, segment = best // (q - 1), best % (q - 1)
    rows = torch.arange(n, device=x0.device)
    seg_len, seg_angle = length[rows, lane], angle[rows, lane]  # [N, Q-1] of the chosen lane
    cumulative = torch.cat([seg_len.new_zeros(n, 1), seg_len.cumsum(dim=1)], dim=1)  # [N, Q]
    s0 = cumulative[rows, segment] + u[rows, lane, segment] * seg_len[rows, segment]
    t = step_s * torch.arange(1, steps + 1, device=x0.device, dtype=x0.dtype)
    s = s0[:, None] + x0[:, 3:4].clamp_min(0.0) * t  # [N, T] arc length along the lane
    # the segment holding each arc length: the last one whose start lies at or before it (past the end: the last)
    index = (torch.searchsorted(cumulative[:, 1:-1].contiguous(), s.contiguous(), right=True)).clamp(max=q - 2)
    along = s - cumulative.gather(1, index)
    heading = seg_angle.gather(1, index)
    origin = centrelines[rows, lane][:, :-1].gather(1, index[..., None].expand(-1, -1, 2))
    xy = origin + along[..., None] * torch.stack([heading.cos(), heading.sin()], dim=-1)
    return torch.cat([xy, heading[..., None]], dim=-1), found

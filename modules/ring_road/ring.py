"""Ring-road geometry (paper appendix "A Simple Simulated Scenario"): the ideal circle is centred at the
origin and driven counter-clockwise at 1 m/s, sampled at 1 Hz, so one step is 1 m of arc. Poses are
(x, y, yaw) [..., 3]. Everything is plain differentiable torch: UrbanDriver back-propagates through it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from core.geometry import from_frame, points_to_frame, to_frame, wrap_angle

SPEED = 1.0  # m/s
DT = 1.0  # s
STEP = SPEED * DT  # arc length of one step (m)


def circle_pose(radius: Tensor, angle: Tensor) -> Tensor:
    """The expert's pose at polar angle `angle` on the circle: heading along the counter-clockwise tangent."""
    x, y = radius * torch.cos(angle), radius * torch.sin(angle)
    return torch.stack([x, y, wrap_angle(angle + math.pi / 2)], dim=-1)


def expert_poses(radius: Tensor, angle: Tensor, steps: Tensor) -> Tensor:
    """Expert poses [B, S, 3] `steps` ([S], in steps) from the pose at `angle`; radius and angle are [B]."""
    return circle_pose(radius[:, None], angle[:, None] + steps * STEP / radius[:, None])


def circle_polyline(pose: Tensor, radius: Tensor, points: int = 20, behind: int = 2) -> Tensor:
    """The circle as a centreline [B, points, 2] in the frame of pose [B, 3] (the lane anchor's map on the
    ring): points one step of arc apart, counter-clockwise, from ``behind`` steps before the point nearest the
    pose."""
    angle = torch.atan2(pose[:, 1], pose[:, 0])
    steps = torch.arange(points, dtype=pose.dtype, device=pose.device) - behind
    world = expert_poses(radius, angle, steps)[..., :2]
    return points_to_frame(world, pose)


def nearest_circle_point(xy: Tensor, radius: Tensor) -> Tensor:
    """The point of the ideal circle (radius [B]) closest to each point of xy [B, N, 2]."""
    return xy * (radius[:, None, None] / xy.norm(dim=-1, keepdim=True))


def arc_step(curvature: Tensor, distance: float) -> Tensor:
    """Pose [B, 3] reached after `distance` along an arc of `curvature` [B] from the frame origin, heading
    +x; sinc keeps it exact and smooth through zero curvature."""
    turn = curvature * distance
    x = distance * torch.sinc(turn / math.pi)
    y = distance * (turn / 2) * torch.sinc(turn / (2 * math.pi)).square()
    return torch.stack([x, y, turn], dim=-1)


def pure_pursuit(pose: Tensor, radius: Tensor, lookahead: float) -> Tensor:
    """One step [B, 3] from pose [B, 3] along the arc through the circle point `lookahead` m of arc ahead of
    the nearest one: on the circle this is the expert's next pose exactly, off it the path steers back."""
    angle = torch.atan2(pose[:, 1], pose[:, 0]) + lookahead / radius
    goal = to_frame(circle_pose(radius, angle)[:, None], pose)[:, 0]
    curvature = 2 * goal[:, 1] / goal[:, :2].square().sum(dim=-1)  # 2 sin(alpha) / d
    return from_frame(arc_step(curvature, STEP)[:, None], pose)[:, 0]


def recovery_path(pose: Tensor, radius: Tensor, steps: int, lookahead: float) -> Tensor:
    """`steps` pure-pursuit steps [B, steps, 3] from pose [B, 3]: the kinematic refit back to the circle."""
    path = []
    for _ in range(steps):
        pose = pure_pursuit(pose, radius, lookahead)
        path.append(pose)
    return torch.stack(path, dim=1)


def drift_off_circle(history: Tensor, lateral: Tensor, yaw: Tensor) -> Tensor:
    """Perturb an expert history [B, H, 3] (oldest first) into a drift away from the circle: the newest pose
    moves radially by `lateral` [B] (m, + outwards) and turns by `yaw` [B] (+ left, i.e. inwards); going back
    in time the offset changes along that heading error, so the history stays one consistent path."""
    steps_back = torch.arange(history.shape[1] - 1, -1, -1, dtype=history.dtype, device=history.device)
    offset = lateral[:, None] + steps_back * STEP * torch.sin(yaw[:, None])  # heading in = came from outside
    direction = history[..., :2] / history[..., :2].norm(dim=-1, keepdim=True)
    xy = history[..., :2] + offset[..., None] * direction
    return torch.cat([xy, wrap_angle(history[..., 2:] + yaw[:, None, None])], dim=-1)

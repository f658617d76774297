"""Closed-loop metrics (Table 1 and 2) as torchmetrics: sum/count states, so DDP reduces them exactly.

Every metric takes whole rollouts of a batch of scenes, aligned on the scenes' frames: poses [B, T, 3]
(x, y, yaw in the world frame, float64), and ``mask`` bool [B, T], True on the frames that are evaluated
(the simulation's first frame, taken from the log, up to the scene's end). Scene rates count a scene as
failed when anything fails at any evaluated frame; each has ``per_scene`` for the per-scene table.
"""

from __future__ import annotations

import torch
from scipy.signal import savgol_filter
from torch import Tensor
from torchmetrics import Metric

from core.geometry import wrap_angle
from modules.metrics.boxes import boxes_intersect, footprint_boxes


class _SceneRate(Metric):
    """Percentage of scenes for which ``per_scene`` is True. ``update`` (torchmetrics' own, so its update
    bookkeeping holds) keeps the batch's per-scene values in ``last_per_scene`` for the per-scene table."""

    full_state_update = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.add_state("failed", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("scenes", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.last_per_scene: Tensor | None = None

    def per_scene(self, *args: Tensor) -> Tensor:
        raise NotImplementedError

    def update(self, *args: Tensor) -> None:
        self._count(self.per_scene(*args))

    def _count(self, failed: Tensor) -> None:
        self.failed += failed.sum()
        self.scenes += failed.numel()
        self.last_per_scene = failed

    def compute(self) -> Tensor:
        return 100.0 * self.failed / self.scenes.clamp_min(1.0)


# Two boxes whose centres are farther apart than the sum of their half diagonals plus this are apart by more than
# boxes_intersect's tolerance on one of its axes (a rectangle's gap along its best edge normal is at least the
# Euclidean gap / sqrt 2), so skipping them changes no result.
REACH_MARGIN_M = 1e-3


def near_enough(a: Tensor, b: Tensor) -> Tensor:
    """bool [...]: the boxes a and b [..., 5] (broadcast) whose circumscribed circles come within REACH_MARGIN_M."""
    reach = 0.5 * (a[..., 3:5].norm(dim=-1) + b[..., 3:5].norm(dim=-1)) + REACH_MARGIN_M
    return (b[..., :2] - a[..., :2]).norm(dim=-1) <= reach


class CollisionRate(_SceneRate):
    """Collision %: the ego footprint at the simulated pose intersects an agent's box at some frame."""

    def __init__(self, length: float, width: float, centre_offset: float = 0.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.length, self.width, self.centre_offset = length, width, centre_offset

    def first_collision(self, pose: Tensor, agents: Tensor, agents_valid: Tensor, mask: Tensor) -> Tensor:
        """int [B]: the first colliding frame of each scene, -1 if none. agents [B, T, A, 5] boxes
        (x, y, yaw, length, width), agents_valid bool [B, T, A]."""
        ego = footprint_boxes(pose, self.length, self.width, self.centre_offset)
        hit = agents_valid & near_enough(ego[:, :, None], agents)
        pairs = hit.nonzero(as_tuple=True)  # the overlap test, the costly part, on the pairs within reach only
        hit[pairs] = boxes_intersect(ego[pairs[:-1]], agents[pairs])
        hit = hit.any(-1) & mask
        first = hit.to(torch.uint8).argmax(dim=1)
        return torch.where(hit.any(dim=1), first, torch.full_like(first, -1))

    def per_scene(self, pose: Tensor, agents: Tensor, agents_valid: Tensor, mask: Tensor) -> Tensor:
        return self.first_collision(pose, agents, agents_valid, mask) >= 0

    def update(self, pose: Tensor, agents: Tensor, agents_valid: Tensor, mask: Tensor) -> None:
        """Also keeps the first colliding frames in ``last_first_collision``: the scorer reports them, and
        the overlap test is the costliest metric, so it runs once."""
        self.last_first_collision = self.first_collision(pose, agents, agents_valid, mask)
        self._count(self.last_first_collision >= 0)


def distance_to_polyline(points: Tensor, polyline: Tensor, valid: Tensor) -> Tensor:
    """[B, T] distance from each point [B, T, 2] to the polyline [B, F, 2] through its valid vertices (valid
    bool [B, F]; a segment needs both ends valid); a single valid vertex is a point."""
    start, end = polyline[:, :-1], polyline[:, 1:]
    seg_ok = valid[:, :-1] & valid[:, 1:]
    d = end - start  # [B, S, 2]
    rel = points[:, :, None] - start[:, None]  # [B, T, S, 2]
    u = ((rel * d[:, None]).sum(-1) / d.square().sum(-1).clamp_min(1e-12)[:, None]).clamp(0.0, 1.0)
    dist = (rel - u[..., None] * d[:, None]).norm(dim=-1)
    dist = torch.where(seg_ok[:, None], dist, torch.inf).amin(dim=-1)
    to_vertex = torch.where(valid[:, None], (points[:, :, None] - polyline[:, None]).norm(dim=-1), torch.inf)
    return torch.minimum(dist, to_vertex.amin(dim=-1))


class LateralDeviationRate(_SceneRate):
    """Off-road % as the paper (after UrbanDriver) defines it for Lyft: the simulated position is farther
    than ``threshold`` m from the logged ego path at some frame."""

    def __init__(self, threshold: float = 2.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.threshold = threshold

    def per_scene(self, sim_xy: Tensor, log_xy: Tensor, log_valid: Tensor, mask: Tensor) -> Tensor:
        deviation = distance_to_polyline(sim_xy, log_xy, log_valid)
        return (torch.where(mask, deviation, 0.0) > self.threshold).any(dim=1)


class DistanceToReferenceRate(_SceneRate):
    """l5kit's off-reference validator: over the first ``fraction`` of the evaluated frames, the distance to
    the nearest logged ego position exceeds ``threshold`` m (4 m in l5kit)."""

    def __init__(self, threshold: float = 4.0, fraction: float = 0.8, **kwargs) -> None:
        super().__init__(**kwargs)
        self.threshold, self.fraction = threshold, fraction

    def per_scene(self, sim_xy: Tensor, log_xy: Tensor, log_valid: Tensor, mask: Tensor) -> Tensor:
        rank = mask.cumsum(dim=1)  # 1-based position among the evaluated frames
        head = mask & (rank <= torch.floor(self.fraction * mask.sum(dim=1, keepdim=True)))
        nearest = torch.where(log_valid[:, None], (sim_xy[:, :, None] - log_xy[:, None]).norm(dim=-1), torch.inf)
        return (torch.where(head, nearest.amin(dim=-1), 0.0) > self.threshold).any(dim=1)


class DrivableAreaRate(_SceneRate):
    """Off-road % for nuPlan (the devkit's drivable_area_compliance): some footprint corner is more than
    ``threshold`` m outside the drivable area. Input: each corner's distance outside [B, T, 4] (0 inside),
    from ``pipelines.datasets.nuplan.drivable.DrivableArea``."""

    def __init__(self, threshold: float = 0.3, **kwargs) -> None:
        super().__init__(**kwargs)
        self.threshold = threshold

    def per_scene(self, corner_outside_m: Tensor, mask: Tensor) -> Tensor:
        return ((corner_outside_m > self.threshold).any(dim=-1) & mask).any(dim=1)


def second_difference(xy: Tensor, mask: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """(|acceleration| [B, T], valid [B, T]) by central second differences of positions at the frame rate;
    valid where the frame and both neighbours are evaluated."""
    acc = torch.zeros(xy.shape[:2], dtype=xy.dtype, device=xy.device)
    acc[:, 1:-1] = (xy[:, 2:] - 2 * xy[:, 1:-1] + xy[:, :-2]).norm(dim=-1) / dt**2
    valid = torch.zeros_like(mask)
    valid[:, 1:-1] = mask[:, 2:] & mask[:, 1:-1] & mask[:, :-2]
    return acc, valid


class _StepMean(Metric):
    """Mean of a per-frame quantity over every evaluated frame of every scene; ``update`` keeps the batch's
    per-scene means in ``last_per_scene``."""

    full_state_update = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.add_state("total", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.last_per_scene: Tensor | None = None

    def per_step(self, *args: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def per_scene(self, *args: Tensor) -> Tensor:
        """[B]: each scene's mean (NaN for a scene without evaluated frames)."""
        value, valid = self.per_step(*args)
        return torch.where(valid, value, 0.0).sum(1) / valid.sum(1)

    def update(self, *args: Tensor) -> None:
        """Adds the frames of a batch; keeps each scene's mean [B] in ``last_per_scene``."""
        value, valid = self.per_step(*args)
        sums = torch.where(valid, value, 0.0).sum(1)
        self.total += sums.sum()
        self.count += valid.sum()
        self.last_per_scene = sums / valid.sum(1)

    def compute(self) -> Tensor:
        return self.total / self.count.clamp_min(1.0)


class DiscomfortRate(_StepMean):
    """Discomfort %: frames whose |acceleration| (finite differences of the simulated positions at the
    simulation rate) exceeds ``threshold`` m/s^2 (the paper's 3)."""

    def __init__(self, dt: float, threshold: float = 3.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.dt, self.threshold = dt, threshold

    def per_step(self, xy: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        acc, valid = second_difference(xy, mask, self.dt)
        return 100.0 * (acc > self.threshold).to(xy.dtype), valid


class L2Error(_StepMean):
    """L2 (m): distance between the simulated and the logged ego position, averaged over frames."""

    def per_step(self, sim_xy: Tensor, log_xy: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        return (sim_xy - log_xy).norm(dim=-1), mask


# nuPlan's ego_is_comfortable bounds (devkit metric configuration).
NUPLAN_COMFORT = {"lon_accel": (-4.05, 2.40), "lat_accel": 4.89, "yaw_rate": 0.95, "yaw_accel": 1.93,
                  "lon_jerk": 4.13, "jerk": 8.37}


def savgol(signal: Tensor, dt: float, deriv: int, window: int = 15, polyorder: int = 2) -> Tensor:
    """Savitzky-Golay derivative of a 1-D signal [T]; the ends use a polynomial fit to the end window
    (scipy's ``interp`` mode), so a scene's first and last frames get no artificial kink."""
    window = min(window, signal.shape[0] - (signal.shape[0] + 1) % 2)
    if window <= polyorder:
        return torch.zeros_like(signal)
    smooth = savgol_filter(signal.cpu().numpy(), window, polyorder, deriv=deriv, delta=dt, mode="interp")
    return torch.as_tensor(smooth, dtype=signal.dtype, device=signal.device)


class ComfortViolationRate(_SceneRate):
    """nuPlan's ego_is_comfortable as a scene rate: the smoothed longitudinal / lateral acceleration, yaw
    rate, yaw acceleration, longitudinal jerk or jerk magnitude leaves its bound somewhere."""

    def __init__(self, dt: float, **kwargs) -> None:
        super().__init__(**kwargs)
        self.dt = dt

    def signals(self, pose: Tensor) -> dict[str, Tensor]:
        """The smoothed signals of one scene's evaluated poses [T, 3].

        The accelerations are the body frame's, as the devkit's state has them: the smoothed world velocity turned
        into the pose's frame (u), then a = du/dt + yaw_rate x u. Projecting a smoothed world acceleration on the
        heading instead reads a steady turn's end windows, where one quadratic is fitted to 1.5 s of arc, as
        +-2.6 m/s^2 longitudinal."""
        yaw = _unwrap(pose[:, 2])
        c, s = torch.cos(yaw), torch.sin(yaw)
        vel = torch.stack([savgol(pose[:, i], self.dt, 1, polyorder=3) for i in (0, 1)], dim=-1)
        u_lon, u_lat = vel[:, 0] * c + vel[:, 1] * s, -vel[:, 0] * s + vel[:, 1] * c
        yaw_rate = savgol(yaw, self.dt, 1)
        lon = savgol(u_lon, self.dt, 1) - yaw_rate * u_lat
        lat = savgol(u_lat, self.dt, 1) + yaw_rate * u_lon
        acc = torch.stack([lon * c - lat * s, lon * s + lat * c], dim=-1)  # back in the world frame
        jerk = torch.stack([savgol(acc[:, i], self.dt, 1) for i in (0, 1)], dim=-1)
        return {"lon_accel": lon, "lat_accel": lat, "yaw_rate": yaw_rate,
                "yaw_accel": savgol(yaw, self.dt, 2), "lon_jerk": savgol(lon, self.dt, 1), "jerk": jerk.norm(dim=-1)}

    def per_scene(self, pose: Tensor, mask: Tensor) -> Tensor:
        out = torch.zeros(pose.shape[0], dtype=torch.bool, device=pose.device)
        for b in range(pose.shape[0]):
            if mask[b].sum() < 3:
                continue
            sig = self.signals(pose[b][mask[b]])
            lo, hi = NUPLAN_COMFORT["lon_accel"]
            bad = (sig["lon_accel"] < lo) | (sig["lon_accel"] > hi)
            for name in ("lat_accel", "yaw_rate", "yaw_accel", "lon_jerk", "jerk"):
                bad |= sig[name].abs() > NUPLAN_COMFORT[name]
            out[b] = bad.any()
        return out


def _unwrap(angle: Tensor) -> Tensor:
    step = torch.diff(angle)
    step = wrap_angle(step)
    return torch.cat([angle[:1], angle[:1] + torch.cumsum(step, 0)])

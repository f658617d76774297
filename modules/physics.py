"""Physics-informed post-processing of predicted trajectories: the sector boundary constraint and NMS sampling
(appendix "Sector Boundary Application" and "Non-Maximum Suppression (NMS) Sampling")."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

SIGMA_FLOOR = 1e-6  # the appendix samples from N(mu, diag(max(sigma, 1e-6)))


def sector_constraint(
    points: Tensor, origin: Tensor, heading: Tensor, r_max: float, theta_max: float
) -> Tensor:
    """Project points outside the sector {r <= r_max, |angle - heading| <= theta_max} onto its boundary.

    points [..., T, 2] in the world frame, origin [..., 2], heading [...] (radians). Points inside are
    returned unchanged (identity gradient); outside ones get the clamped radius and angle (appendix steps
    a-e).
    """
    cos, sin = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    offset = points - origin[..., None, :]
    dx = offset[..., 0] * cos + offset[..., 1] * sin  # (a) relative position in the ego frame
    dy = -offset[..., 0] * sin + offset[..., 1] * cos
    inside = (dx.square() + dy.square() <= r_max**2) & (torch.atan2(dy, dx).abs() <= theta_max)
    # Polar coordinates only of the points that move: keeps atan2/hypot (and their gradients) away from r = 0.
    dx, dy = torch.where(inside, torch.ones_like(dx), dx), torch.where(inside, torch.zeros_like(dy), dy)
    radius = torch.hypot(dx, dy).clamp(max=r_max)  # (b, c)
    angle = torch.atan2(dy, dx).clamp(-theta_max, theta_max)
    ex, ey = radius * torch.cos(angle), radius * torch.sin(angle)  # (d)
    projected = origin[..., None, :] + torch.stack([ex * cos - ey * sin, ex * sin + ey * cos], dim=-1)  # (e)
    return torch.where(inside[..., None], points, projected)


def sector_constraint_per_step(
    trajectory: Tensor, origin: Tensor, heading: Tensor, r_max: float, theta_max: float
) -> Tensor:
    """Per-step variant: each point is constrained relative to the previous (constrained) point and the
    previous predicted yaw, so r_max is a per-step distance. trajectory [..., T, >=3] (x, y, yaw, ...);
    returns the trajectory with x, y replaced."""
    xy = []
    previous, previous_heading = origin, heading
    for step in range(trajectory.shape[-2]):
        point = sector_constraint(
            trajectory[..., step : step + 1, :2], previous, previous_heading, r_max, theta_max
        )
        previous, previous_heading = point[..., 0, :], trajectory[..., step, 2]
        xy.append(previous)
    return torch.cat([torch.stack(xy, dim=-2), trajectory[..., 2:]], dim=-1)


def nms_sampling(
    mu: Tensor,
    sigma: Tensor,
    pi: Tensor,
    num_samples: int,
    threshold: float,
    samples_per_mode: int,
    generator: torch.Generator | None = None,
    mean_first: bool = False,
) -> tuple[Tensor, Tensor]:
    """Draw samples_per_mode reparameterised trajectories per mode, sort them by their mode's weight, keep
    them greedily while their endpoint (x, y) is farther than threshold from every kept one, and pad with
    the most probable one. ``mean_first``: each mode's first candidate is its mean, so the most probable
    trajectory (the one a planner executes) is the top mode's mean, not a random draw around it.
    mu, sigma (standard deviations) [B, K, T, D], pi [B, K]
    -> (trajectories [B, num_samples, T, D], probs [B, num_samples]), probs inherited from the modes."""
    batch, modes, steps, dim = mu.shape
    noise = torch.randn(
        (batch, modes, samples_per_mode, steps, dim), generator=generator, device=mu.device, dtype=mu.dtype
    )
    if mean_first:
        noise[:, :, 0] = 0.0
    candidates = (mu[:, :, None] + sigma.clamp_min(SIGMA_FLOOR)[:, :, None] * noise).flatten(1, 2)
    candidate_pi = pi[:, :, None].expand(batch, modes, samples_per_mode).flatten(1)
    order = torch.argsort(candidate_pi.detach(), dim=1, descending=True, stable=True)
    endpoints = candidates.detach()[:, :, -1, :2].gather(1, order[..., None].expand(-1, -1, 2))
    alive = torch.ones_like(order, dtype=torch.bool)
    rows = torch.arange(batch, device=mu.device)
    picks = []
    for _ in range(num_samples):
        # First surviving candidate in sorted order; argmax returns the first maximum, so a row with no
        # survivor gets 0, the most probable candidate: that is the padding the appendix asks for.
        pick = alive.to(torch.uint8).argmax(dim=1)
        picks.append(pick)
        alive &= (endpoints - endpoints[rows, pick][:, None]).norm(dim=-1) > threshold
    chosen = order.gather(1, torch.stack(picks, dim=1))
    trajectories = candidates.gather(1, chosen[:, :, None, None].expand(-1, -1, steps, dim))
    return trajectories, candidate_pi.gather(1, chosen)


@dataclass(frozen=True)
class SectorConstraint:
    """The sector constraint as configured (`sector:` in the model config), applied to the MPC references."""

    enabled: bool = True
    mode: str = "origin"  # the appendix: every point vs the current pose; "per_step": vs the previous point
    r_max: float = 50.0
    r_max_per_step: float = 4.0
    theta_max: float = math.pi / 4

    def __post_init__(self) -> None:
        if self.mode not in ("origin", "per_step"):
            raise ValueError(f"sector mode must be 'origin' or 'per_step', got {self.mode!r}")

    def __call__(self, trajectories: Tensor, x0: Tensor) -> Tensor:
        """trajectories [N, S, T, 3] (x, y, yaw), x0 [N, 9] the current state -> constrained trajectories."""
        if not self.enabled:
            return trajectories
        rows, samples = trajectories.shape[:2]
        origin, heading = x0[:, None, :2].expand(rows, samples, 2), x0[:, None, 2].expand(rows, samples)
        if self.mode == "per_step":
            return sector_constraint_per_step(
                trajectories, origin, heading, self.r_max_per_step, self.theta_max
            )
        xy = sector_constraint(trajectories[..., :2], origin, heading, self.r_max, self.theta_max)
        return torch.cat([xy, trajectories[..., 2:]], dim=-1)


@dataclass(frozen=True)
class TrajectorySampler:
    """NMS sampling as configured (`nms:` in the model config); disabled, the mode means sorted by weight."""

    enabled: bool = True
    num_samples: int = 6
    threshold: float = 1.4
    samples_per_mode: int = 4
    mean_first: bool = False

    def __call__(
        self, mu: Tensor, sigma: Tensor, pi: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        if self.enabled:
            return nms_sampling(
                mu, sigma, pi, self.num_samples, self.threshold, self.samples_per_mode, generator, self.mean_first
            )
        probs, order = pi.sort(dim=1, descending=True)
        return mu.gather(1, order[:, :, None, None].expand_as(mu)), probs

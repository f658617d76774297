"""Variational mixture head: K Gaussian trajectory modes with weights, plus a latent v propagated over the
horizon by an LSTM whose per-step read-out shifts the mode means (how v enters is our choice:
docs/paper-notes.md). The linear read-outs are in scaled units around an anchor trajectory (the paper's
absolute metres are ``anchor: none`` with unit scales; why: docs/learning.md)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from modules.lane_anchor import lane_anchor
from modules.precision import float32, full_precision
from modules.scene_encoder import MLP


@dataclass
class MixtureOutput:
    mu: Tensor  # [N, K, T, D]
    log_var: Tensor  # [N, K, T, D], clamped at log_var_max
    pi: Tensor  # [N, K]

    @property
    def sigma(self) -> Tensor:
        return torch.exp(0.5 * self.log_var)


class LatentTrajectory(nn.Module):
    """q(v | h) = N(mu_v, sigma_v^2) with mu_v from an LSTMCell (one step from a learned state) and a linear
    log-variance; v is sampled in training and its mean used in eval, fed to an LSTM at every future step, and
    each step's hidden state is read out linearly as an offset for every mode's mean at that step."""

    def __init__(
        self, d_model: int, latent_dim: int, future_steps: int, out_dim: int, log_var_max: float
    ) -> None:
        super().__init__()
        self.future_steps = future_steps
        self.log_var_max = log_var_max
        self.mean = nn.LSTMCell(d_model, latent_dim)
        # The appendix's (h_init, c_init), learned: a fixed zero state would leave weight_hh without gradient.
        self.initial_state = nn.Parameter(0.1 * torch.randn(2, latent_dim))
        self.log_var = nn.Linear(d_model, latent_dim)
        self.transition = nn.LSTM(latent_dim, latent_dim, batch_first=True)
        self.readout = nn.Linear(latent_dim, out_dim)

    def forward(self, h: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """h [N, d] -> offsets [N, T, out_dim], float32: the recurrence runs with autocast off (a few tiny
        matmuls, error compounding over T steps; and oneDNN has no fp16 LSTM on the CPU)."""
        with full_precision(h):
            h = float32(h)
            initial = self.initial_state[:, None].expand(-1, h.shape[0], -1)
            mu_v, _ = self.mean(h, (initial[0], initial[1]))
            v = mu_v
            if self.training:
                log_var_v = self.log_var(h).clamp(max=self.log_var_max)
                noise = torch.randn(mu_v.shape, generator=generator, device=h.device, dtype=h.dtype)
                v = mu_v + torch.exp(0.5 * log_var_v) * noise
            sequence, _ = self.transition(v[:, None].expand(-1, self.future_steps, -1))
            return self.readout(sequence)


ANCHORS = ("none", "pose", "constant_velocity", "lane")
ANCHOR_STARTS = ("state", "origin")
ANCHOR_HEADINGS = ("state", "frame")


def anchor_trajectory(x0: Tensor, steps: int, step_s: float, kind: str) -> Tensor:
    """The trajectory [N, T, 3] (x, y, yaw) from the MPC state x0 [N, 9] (x, y, psi, v_x along the heading,
    ...): ``pose`` stays at the current pose, ``constant_velocity`` drives on at the current speed and heading
    (the closed loop's constant-velocity reference)."""
    speed = x0[:, 3:4] if kind == "constant_velocity" else torch.zeros_like(x0[:, 3:4])
    distance = speed * step_s * torch.arange(1, steps + 1, device=x0.device, dtype=x0.dtype)
    psi = x0[:, 2:3]
    x = x0[:, 0:1] + torch.cos(psi) * distance
    y = x0[:, 1:2] + torch.sin(psi) * distance
    return torch.stack([x, y, psi.expand_as(x)], dim=-1)


def state_features(x0: Tensor) -> Tensor:
    """[N, 7] of the MPC state x0 [N, 9] for the head's state input: position (m / 10), heading as cos / sin,
    velocity along / across the heading (m/s / 10), yaw rate (rad/s) and acceleration along it (m/s^2 / 3),
    each scaled to about unit size for the MLP's first linear layer."""
    return torch.stack([x0[:, 0] / 10, x0[:, 1] / 10, torch.cos(x0[:, 2]), torch.sin(x0[:, 2]), x0[:, 3] / 10,
                        x0[:, 5], x0[:, 6] / 3], dim=-1)


class VariationalMixtureHead(nn.Module):
    def __init__(
        self,
        d_model: int,
        future_steps: int,
        num_modes: int = 6,
        act_dim: int = 3,
        latent_dim: int = 16,
        latent: bool = True,
        log_var_max: float = 10.0,
        anchor: str = "none",
        anchor_at: str = "state",
        anchor_heading: str = "state",
        output_scale: tuple[float, ...] | None = None,
        step_s: float = 0.2,
        state_input: bool = False,
    ) -> None:
        """``output_scale`` (one per action dimension, default 1) multiplies the mean read-out and shifts the
        log-variance read-out by 2 log(scale), so unit-sized network outputs mean scale-sized offsets;
        with an anchor other than ``none`` the offsets are along / across the current heading around it, and
        the anchor starts at the ego's current position (``anchor_at: state``) or at the frame's origin, and
        runs along the ego's heading (``anchor_heading: state``) or along the frame's x-axis (``frame``: the
        means then do not turn with the ego, so in closed loop the MPC, which starts from the ego's true
        heading, steers a heading error back; docs/learning.md).
        ``state_input`` adds an embedding of the MPC's initial state x0 to the context (not in the paper: the
        goal-only ego input leaves the network blind to the ego's heading and speed; docs/learning.md)."""
        super().__init__()
        if anchor not in ANCHORS:
            raise ValueError(f"head.anchor must be one of {ANCHORS}, got {anchor!r}")
        if anchor_at not in ANCHOR_STARTS:
            raise ValueError(f"head.anchor_at must be one of {ANCHOR_STARTS}, got {anchor_at!r}")
        if anchor_heading not in ANCHOR_HEADINGS:
            raise ValueError(f"head.anchor_heading must be one of {ANCHOR_HEADINGS}, got {anchor_heading!r}")
        if anchor == "lane" and (anchor_at, anchor_heading) != ("state", "state"):
            raise ValueError("head.anchor=lane starts at the ego and follows its lane: leave anchor_at and "
                             "anchor_heading at state")
        scale = torch.ones(act_dim) if output_scale is None else torch.tensor(output_scale, dtype=torch.float32)
        if scale.shape != (act_dim,) or bool((scale <= 0).any()):
            raise ValueError(f"head.output_scale needs {act_dim} positive values, got {output_scale}")
        self.register_buffer("scale", scale, persistent=False)
        self.anchor, self.anchor_at, self.anchor_heading, self.step_s = anchor, anchor_at, anchor_heading, step_s
        self.shape = (num_modes, future_steps, act_dim)
        self.log_var_max = log_var_max
        size = num_modes * future_steps * act_dim
        self.mu = nn.Linear(d_model, size)
        self.log_var = nn.Linear(d_model, size)
        self.pi = MLP(d_model, d_model, num_modes)
        self.state = MLP(7, d_model, d_model) if state_input else None
        self.latent = (
            LatentTrajectory(d_model, latent_dim, future_steps, num_modes * act_dim, log_var_max)
            if latent
            else None
        )

    def forward(
        self, h: Tensor, generator: torch.Generator | None = None, x0: Tensor | None = None,
        lanes: tuple[Tensor, Tensor] | None = None,
    ) -> MixtureOutput:
        """h [N, d] (and the current MPC state x0 [N, 9] when anchored; for ``anchor: lane`` also the newest
        frame's lane centrelines [N, P, Q, 2] and mask [N, P]) -> mixture parameters, float32 whatever the
        autocast dtype (sampling, MPC and the losses take them from here)."""
        modes, steps, act = self.shape
        if self.state is not None:
            if x0 is None:
                raise ValueError("head.state_input needs the current state x0")
            h = h + self.state(state_features(x0).to(h.dtype))
        mu = float32(self.mu(h)).view(-1, *self.shape)
        if self.latent is not None:
            offsets = self.latent(h, generator).view(-1, steps, modes, act).transpose(1, 2)
            mu = mu + offsets
        mu = mu * self.scale
        log_var = float32(self.log_var(h)).view(-1, *self.shape) + 2 * torch.log(self.scale)
        log_var = log_var.clamp(max=self.log_var_max)
        if self.anchor != "none":
            if x0 is None:
                raise ValueError(f"head.anchor={self.anchor} needs the current state x0")
            mu = self._around_anchor(mu, x0, lanes)
        return MixtureOutput(mu=mu, log_var=log_var, pi=torch.softmax(float32(self.pi(h)), dim=-1))

    def _around_anchor(self, offsets: Tensor, x0: Tensor, lanes: tuple[Tensor, Tensor] | None) -> Tensor:
        """Offsets [N, K, T, D] along / across the anchor's heading -> means in the sample frame. In closed loop
        the origin is the ego (no perturbation), so the two starts differ in training only (docs/learning.md)."""
        if self.anchor_at == "origin":
            x0 = torch.cat([torch.zeros_like(x0[:, :2]), x0[:, 2:]], dim=-1)
        if self.anchor_heading == "frame":
            x0 = torch.cat([x0[:, :2], torch.zeros_like(x0[:, 2:3]), x0[:, 3:]], dim=-1)
        steps = self.shape[1]
        if self.anchor == "lane":
            if lanes is None:
                raise ValueError("head.anchor=lane needs the newest frame's lanes")
            straight = anchor_trajectory(x0, steps, self.step_s, "constant_velocity")
            on_lane, found = lane_anchor(*lanes, x0, steps, self.step_s)
            anchor = torch.where(found[:, None, None], on_lane, straight)[:, None]
        else:
            anchor = anchor_trajectory(x0, steps, self.step_s, self.anchor)[:, None]
        c, s = torch.cos(anchor[..., 2]), torch.sin(anchor[..., 2])  # [N, 1, T]: the heading the offsets turn with
        along, across = offsets[..., 0], offsets[..., 1]
        xy = torch.stack([c * along - s * across, s * along + c * across], dim=-1)
        return torch.cat([anchor[..., :2] + xy, anchor[..., 2:3] + offsets[..., 2:3], offsets[..., 3:]], dim=-1)

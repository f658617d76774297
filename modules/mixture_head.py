"""Variational mixture head: K Gaussian trajectory modes with weights, plus a latent v propagated over the
horizon by an LSTM whose per-step read-out shifts the mode means (how v enters is our choice:
docs/paper-notes.md)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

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
    ) -> None:
        super().__init__()
        self.shape = (num_modes, future_steps, act_dim)
        self.log_var_max = log_var_max
        size = num_modes * future_steps * act_dim
        self.mu = nn.Linear(d_model, size)
        self.log_var = nn.Linear(d_model, size)
        self.pi = MLP(d_model, d_model, num_modes)
        self.latent = (
            LatentTrajectory(d_model, latent_dim, future_steps, num_modes * act_dim, log_var_max)
            if latent
            else None
        )

    def forward(self, h: Tensor, generator: torch.Generator | None = None) -> MixtureOutput:
        """h [N, d] -> mixture parameters, float32 whatever the autocast dtype (sampling, MPC and the losses
        take them from here)."""
        modes, steps, act = self.shape
        mu = float32(self.mu(h)).view(-1, *self.shape)
        if self.latent is not None:
            offsets = self.latent(h, generator).view(-1, steps, modes, act).transpose(1, 2)
            mu = mu + offsets
        log_var = float32(self.log_var(h)).view(-1, *self.shape).clamp(max=self.log_var_max)
        return MixtureOutput(mu=mu, log_var=log_var, pi=torch.softmax(float32(self.pi(h)), dim=-1))

"""Training losses (Methods "Loss Function" and appendix "Loss Calculation"), with masks for unavailable
ground-truth steps and for prediction rows of padded frames."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from core.geometry import wrap_angle

if TYPE_CHECKING:
    from modules.physvarmix import PhysVarMixOutput

VARIANCE_EPS = 1e-6


def _masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    mask = mask.to(values.dtype).expand_as(values)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def position_loss(trajectories: Tensor, target: Tensor, step_mask: Tensor) -> Tensor:
    """L_pos: |dx| + |dy| averaged over rows, samples and valid steps. trajectories [N, S, T, >=2],
    target [N, T, >=2], step_mask [N, T]."""
    error = (trajectories[..., :2] - target[:, None, :, :2]).abs().sum(dim=-1)
    return _masked_mean(error, step_mask[:, None])


def yaw_loss(trajectories: Tensor, target: Tensor, step_mask: Tensor) -> Tensor:
    """L_yaw: |wrapped yaw error| averaged like L_pos."""
    error = wrap_angle(trajectories[..., 2] - target[:, None, :, 2]).abs()
    return _masked_mean(error, step_mask[:, None])


def uncertainty_loss(log_var: Tensor, row_mask: Tensor) -> Tensor:
    """L_unc = -mean log(sigma^2 + 1e-6) over rows, modes, steps and dimensions. log_var [N, K, T, D]."""
    return _masked_mean(-torch.log(log_var.exp() + VARIANCE_EPS), row_mask[:, None, None, None])


def categorical_kl_uniform(pi: Tensor, row_mask: Tensor) -> Tensor:
    """L_KL = mean_n sum_k pi_k log(pi_k / (1/K)). pi [N, K]."""
    kl = (pi * (torch.log(pi.clamp_min(1e-12)) + math.log(pi.shape[-1]))).sum(dim=-1)
    return _masked_mean(kl, row_mask)


def mixture_nll(mu: Tensor, log_var: Tensor, pi: Tensor, target: Tensor, step_mask: Tensor) -> Tensor:
    """Auxiliary loss: negative log-likelihood of the ground truth under the predicted mixture
    p(y | h) = sum_k pi_k N(y | mu_k, Sigma_k) (Methods), per valid step, averaged over rows with a valid
    step.
    mu, log_var [N, K, T, D], pi [N, K], target [N, T, D], step_mask [N, T]."""
    diff = target[:, None] - mu
    diff = torch.cat([diff[..., :2], wrap_angle(diff[..., 2:3]), diff[..., 3:]], dim=-1)
    log_density = -0.5 * (diff.square() * torch.exp(-log_var) + log_var + math.log(2 * math.pi)).sum(dim=-1)
    mask = step_mask[:, None].to(mu.dtype)
    per_mode = (log_density * mask).sum(dim=-1)  # [N, K]
    nll = -torch.logsumexp(torch.log(pi.clamp_min(1e-12)) + per_mode, dim=-1)
    steps = step_mask.sum(dim=-1)
    return _masked_mean(nll / steps.clamp_min(1), steps > 0)


TRAJECTORY_LOSS_ON = ("smoothed", "top_mean")


class PhysVarMixLoss(nn.Module):
    """L = L_pos + w_yaw L_yaw + w_unc L_unc + w_KL L_KL + w_aux L_aux; returns every term and the total.

    Two departures for the ring-road study (docs/ring-road.md), off by default: ``trajectory_loss_on="top_mean"``
    takes L_pos and L_yaw on the most probable reference (the top mode's mean after the sector constraint) instead
    of on every smoothed trajectory, so the MPC runs in closed loop but is not trained through;
    ``aux_mean_detached`` stops L_aux's gradient into the mixture means (it then fits variances and weights only).
    """

    def __init__(
        self,
        yaw_weight: float = 1.0,
        unc_weight: float = 0.1,
        kl_weight: float = 0.01,
        aux_weight: float = 0.3,
        trajectory_loss_on: str = "smoothed",
        aux_mean_detached: bool = False,
    ) -> None:
        super().__init__()
        if trajectory_loss_on not in TRAJECTORY_LOSS_ON:
            raise ValueError(f"trajectory_loss_on must be one of {TRAJECTORY_LOSS_ON}, got {trajectory_loss_on!r}")
        self.weights = {"pos": 1.0, "yaw": yaw_weight, "unc": unc_weight, "kl": kl_weight, "aux": aux_weight}
        self.trajectory_loss_on, self.aux_mean_detached = trajectory_loss_on, aux_mean_detached

    def forward(self, output: PhysVarMixOutput, target: Tensor, target_mask: Tensor) -> dict[str, Tensor]:
        """target [N, T, 3], target_mask [N, T], aligned with the output rows (batch.select_targets)."""
        rows = output.row_mask
        steps = target_mask & rows[:, None]
        mixture = output.mixture
        trajectories = output.trajectories if self.trajectory_loss_on == "smoothed" else output.references[:, :1]
        mu = mixture.mu.detach() if self.aux_mean_detached else mixture.mu
        terms = {
            "pos": position_loss(trajectories, target, steps),
            "yaw": yaw_loss(trajectories, target, steps),
            "unc": uncertainty_loss(mixture.log_var, rows),
            "kl": categorical_kl_uniform(mixture.pi, rows),
            "aux": mixture_nll(mu, mixture.log_var, mixture.pi, target, steps),
        }
        terms["loss"] = sum(self.weights[name] * value for name, value in terms.items())
        return terms


def normalised_l1(trajectory: Tensor, target: Tensor, step_mask: Tensor, scale: Tensor, weights: Tensor,
                  row_weights: Tensor | None = None) -> Tensor:
    """The l5kit baselines' loss: L1 of (x, y, yaw) [N, T, 3] against target [N, T, 3], each channel in units of
    ``scale`` [T, 3] (l5kit's target normalisation: positions relative to a scale growing with the horizon, yaw in
    radians) and weighted by ``weights`` [3] (l5kit's weights_scaling), averaged over valid steps and channels.
    ``row_weights`` [N] (UrbanDriver's unroll discount) weight each row's steps in that average."""
    error = torch.cat([trajectory[..., :2] - target[..., :2], wrap_angle(trajectory[..., 2:3] - target[..., 2:3])], -1)
    mask = step_mask[..., None].to(error.dtype)
    if row_weights is not None:
        mask = mask * row_weights[:, None, None]
    return _masked_mean(error.abs() / scale * weights, mask)

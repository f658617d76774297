"""CCIL's smoother: a batched, differentiable LQR on a chain of integrators, with the MPC's cost weights
(``modules.mpc.MPCConfig``: one definition of the weights for both smoothers).

Each of x, y and psi is a triple integrator whose third derivative (the jerk) is the control, held over each
step (the exact zero-order-hold discretisation), so the 9 states are [x, y, psi, x', y', psi', x'', y'', psi'']
(the MPC's layout, but the derivatives are the sample frame's, not the body frame's) and the 3 controls
[x''', y''', psi''']:

    p_{t+1} = p_t + dt p'_t + dt^2 / 2 p''_t + dt^3 / 6 u_t
    p'_{t+1} = p'_t + dt p''_t + dt^2 / 2 u_t
    p''_{t+1} = p''_t + dt u_t

The cost over the steps t = 1..T of the reference (x, y, yaw):

    J = sum_t pos_w |xy_t - ref_xy_t|^2 + yaw_w (psi_t - ref_psi_t)^2 + acc_w |xy''_t|^2
          + yaw_vel_w (psi'_t - r_t)^2 + yaw_acc_w psi''_t^2 + control_w |u_{t-1}|^2

with r_t the reference's yaw rate (``yaw_rate_reference``, as the MPC's) or 0. The MPC's settings that have no
counterpart here (``yaw_control_w``, ``jerk_w``: its controls are accelerations; the bounds, iterations and
solvers) are not read. The problem is unconstrained and quadratic, and the three axes decouple: per axis the
controls solve one T x T system of normal equations (G^T W G + control_w I) U = G^T W (target - F s_0), with
F s_0 the free response and G the response to the controls; the matrix is the same for every row, so one batched
Cholesky solve gives the exact optimum, and autograd differentiates it in the reference and the initial state.
"""

from __future__ import annotations

import torch
from torch import Tensor

from core.contract import STATE_DIM
from modules.mpc import MPCConfig, mpc_config, reference_yaw_rate, unwrap_yaw
from modules.precision import full_precision

AXES = 3  # x, y, psi
ORDERS = 3  # the value and its first and second derivatives


def chain_state(x0: Tensor) -> Tensor:
    """The batch's MPC state ``ego_state0`` [..., 9] (velocities and accelerations along / across the heading) as
    the chain of integrators' state [..., 9]: [x, y, psi, x', y', psi', x'', y'', psi''] in the sample frame."""
    c, s = torch.cos(x0[..., 2]), torch.sin(x0[..., 2])

    def to_frame(along: Tensor, across: Tensor) -> list[Tensor]:
        return [c * along - s * across, s * along + c * across]

    return torch.stack([x0[..., 0], x0[..., 1], x0[..., 2], *to_frame(x0[..., 3], x0[..., 4]), x0[..., 5],
                        *to_frame(x0[..., 6], x0[..., 7]), x0[..., 8]], dim=-1)


class LQRSmoother:
    """Turns reference trajectories (x, y, yaw of steps 1..T) into the chain of integrators' optimal states."""

    def __init__(self, **overrides: object) -> None:
        """Keywords are MPCConfig's fields (an unknown one raises TypeError), as ``MPCSmoother``'s."""
        self.config: MPCConfig = mpc_config(**overrides)

    def weights(self, like: Tensor) -> Tensor:
        """[axes, orders] cost weights of the states: x and y (pos_w, 0, acc_w), psi (yaw_w, yaw_vel_w,
        yaw_acc_w)."""
        c = self.config
        return like.new_tensor([[c.pos_w, 0.0, c.acc_w], [c.pos_w, 0.0, c.acc_w], [c.yaw_w, c.yaw_vel_w, c.yaw_acc_w]])

    def responses(self, steps: int, like: Tensor) -> tuple[Tensor, Tensor]:
        """(F [T, 3, 3], G [T, 3, T]): one axis's states at steps 1..T are F s_0 + G u for the initial state s_0
        (value, first, second derivative) and the controls u of steps 0..T-1."""
        dt = self.config.dt
        a = like.new_tensor([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        b = like.new_tensor([dt**3 / 6, dt**2 / 2, dt])
        powers = [torch.eye(ORDERS, dtype=like.dtype, device=like.device)]
        for _ in range(steps):
            powers.append(a @ powers[-1])
        free = torch.stack(powers[1:])  # A^t, t = 1..T
        kicks = torch.stack([p @ b for p in powers[:steps]])  # A^k B: a control's effect k steps later, [T, 3]
        lag = torch.arange(steps)[:, None] - torch.arange(steps)[None]  # step t + 1 from control j: A^(t - j) B
        forced = torch.where((lag >= 0)[..., None], kicks[lag.clamp_min(0)], 0.0)  # [T, T(controls), 3]
        return free, forced.permute(0, 2, 1)

    def targets(self, reference: Tensor) -> Tensor:
        """[B, T, axes, orders]: the values the states are pulled to (the reference's x, y, psi, psi's rate; 0 for
        the rest, whose weights are 0 or the accelerations')."""
        target = reference.new_zeros(*reference.shape[:-1], AXES, ORDERS)
        target[..., 0] = reference
        if self.config.yaw_rate_reference:
            target[..., 2, 1] = reference_yaw_rate(reference, self.config.dt)[..., 0]
        return target

    def solve(self, reference: Tensor, x0: Tensor) -> tuple[Tensor, Tensor]:
        """(controls [B, T, 3], states [B, T, 9]) of the optimum for references [B, T, 3] and the batch's MPC
        states x0 [B, 9]; in float64 inside (T x T normal equations of a triple integrator are ill-conditioned for
        float32), returned in the reference's dtype (float32 under mixed precision too)."""
        dtype = torch.promote_types(reference.dtype, torch.float32)
        with full_precision(reference):
            reference, x0 = reference.double(), x0.double()
            reference = unwrap_yaw(reference, x0)
            steps = reference.shape[-2]
            free, forced = self.responses(steps, reference)
            weights = self.weights(reference)  # [axes, orders]
            start = chain_state(x0).view(-1, ORDERS, AXES).transpose(1, 2)  # [B, axes, orders]
            residual = self.targets(reference).transpose(1, 2) - torch.einsum("tij,baj->bati", free, start)
            # normal equations per axis: H [axes, T, T], rhs [B, axes, T]
            hessian = torch.einsum("tik,ai,til->akl", forced, weights, forced)
            hessian = hessian + self.config.control_w * torch.eye(steps, dtype=hessian.dtype, device=hessian.device)
            rhs = torch.einsum("tik,ai,bati->bak", forced, weights, residual)
            factor = torch.linalg.cholesky(hessian).expand(len(rhs), -1, -1, -1)
            controls = torch.cholesky_solve(rhs[..., None], factor)[..., 0]  # [B, axes, T]
            states = torch.einsum("tij,baj->bati", free, start) + torch.einsum("tik,bak->bati", forced, controls)
            states = states.permute(0, 2, 3, 1).reshape(len(rhs), steps, STATE_DIM)  # orders major, as the layout
            return controls.transpose(1, 2).to(dtype), states.to(dtype)

    def smooth(self, reference: Tensor, x0: Tensor) -> Tensor:
        """reference [B, T, 3], x0 [B, 9] (``ego_state0``'s convention) -> the optimal states [B, T, 9] of steps
        1..T: [x, y, psi, x', y', psi', x'', y'', psi''] in the sample frame."""
        return self.solve(reference, x0)[1]

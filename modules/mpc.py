"""MPC smoother: the paper's 9-state vehicle model tracks a reference trajectory under box-bounded controls.

State  x = [x, y, psi, v_x, v_y, psi_dot, a_x, a_y, psi_ddot], controls u = [a_x, a_y, psi_dot] (Methods,
"MPC-Based Trajectory Refinement"). The position update uses v_x cos(psi) / v_x sin(psi), so the states are
not linear in the controls and the tracking problem is a box-constrained nonlinear least-squares problem in
the T x 3 control sequence. Two solvers sit behind `MPCSmoother.smooth`:

- ``slsqp``: scipy SLSQP per trajectory, the paper's reference (exact gradients, no autograd through it).
- ``batched``: projected Gauss-Newton over the whole batch (reduced Newton system on the free controls,
  batched Cholesky, a parallel line search), with a fixed iteration budget. Its gradient is the implicit-
  function gradient of the Gauss-Newton optimality condition: one differentiable Newton step at the detached
  solution.

`python -m pipelines.tools.mpc_bench` compares the two on 384 random feasible references.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import Bounds, minimize
from torch import Tensor

from core.geometry import wrap_angle
from modules.precision import float32, full_precision

CONTROL_DIM = 3
_LINE_SEARCH_STEPS = (1.0, 0.5, 0.25, 0.1, 0.0)


@dataclass(frozen=True)
class MPCConfig:
    """Smoother settings; defaults are the paper's table except where docs/paper-notes.md says otherwise."""

    dt: float = 0.2
    pos_w: float = 1.0
    yaw_w: float = 1.0
    acc_w: float = 0.1
    yaw_vel_w: float = 0.1
    yaw_acc_w: float = 0.1
    control_w: float = 0.01
    yaw_control_w: float = 0.001
    jerk_w: float = 0.01
    u_min: tuple[float, float, float] = (-6.0, -4.0, -1.0)
    u_max: tuple[float, float, float] = (4.0, 4.0, 1.0)
    iterations: int = 5
    damping: float = 1e-6
    slsqp_maxiter: int = 200
    slsqp_ftol: float = 1e-10
    # The yaw-rate state is penalised against the reference's own yaw rate (its yaw's finite differences), not
    # against 0: on constant curvature a zero target makes the smoother under-turn (docs/paper-notes.md).
    yaw_rate_reference: bool = True
    # A car turns only while it moves: with a value (1/m, e.g. 0.2 for a 5 m turning radius) each yaw-rate
    # control is bounded by it times the speed over its step, |psi_dot_t| <= max_curvature |v_x,t|, so a stopped
    # ego does not turn in place. None: the paper's model, whose yaw rate is free of the speed (docs/paper-notes.md).
    max_curvature: float | None = None

    def residual_scale(self) -> tuple[float, ...]:
        """Square roots of the weights of the 12 residuals stacked by `residuals`."""
        tracking = (self.pos_w, self.pos_w, self.yaw_w)  # x, y, psi against the reference
        states = (self.acc_w, self.acc_w, self.yaw_vel_w, self.yaw_acc_w)  # a_x, a_y, psi_dot, psi_ddot
        effort = (self.control_w, self.control_w, self.yaw_control_w)  # u_ax, u_ay, u_psi_dot
        jerk = (self.jerk_w, self.jerk_w)  # (a_{t+1} - a_t) / dt for x and y
        return tuple(math.sqrt(w) for w in tracking + states + effort + jerk)


def mpc_config(**overrides: object) -> MPCConfig:
    """MPCConfig from keywords (a config section), its bounds given as lists or tuples; an unknown keyword raises
    TypeError. The MPC smoother's and CCIL's LQR smoother's (``modules.lqr``) settings."""
    for bound in ("u_min", "u_max"):
        if bound in overrides:
            overrides[bound] = tuple(overrides[bound])
    return MPCConfig(**overrides)


def _exclusive_cumsum(z: Tensor) -> Tensor:
    """[z_0, ..., z_T] -> [0, z_0, z_0 + z_1, ..., sum_{s<T} z_s] (same length)."""
    return torch.cat([torch.zeros_like(z[..., :1]), torch.cumsum(z[..., :-1], dim=-1)], dim=-1)


def rollout(controls: Tensor, x0: Tensor, dt: float) -> Tensor:
    """States of steps 1..T from x0 [..., 9] under controls [..., T, 3], in closed form (cumulative sums).

    Equivalent to iterating the paper's discrete dynamics step by step; vectorised over time for speed.
    """
    a_x_u, a_y_u, yaw_rate_u = controls.unbind(-1)
    x, y, psi, v_x, v_y, psi_dot, a_x, a_y, _ = x0.unbind(-1)
    psi_dot_all = torch.cat([psi_dot[..., None], yaw_rate_u], dim=-1)  # psi_dot_t, t = 0..T
    a_x_all = torch.cat([a_x[..., None], a_x_u], dim=-1)
    a_y_all = torch.cat([a_y[..., None], a_y_u], dim=-1)
    psi_all = psi[..., None] + dt * _exclusive_cumsum(psi_dot_all)
    v_x_all = v_x[..., None] + dt * _exclusive_cumsum(a_x_all)
    v_y_all = v_y[..., None] + dt * _exclusive_cumsum(a_y_all)
    x_all = x[..., None] + dt * _exclusive_cumsum(v_x_all * torch.cos(psi_all))
    y_all = y[..., None] + dt * _exclusive_cumsum(v_x_all * torch.sin(psi_all))
    psi_ddot = (psi_dot_all[..., 1:] - psi_dot_all[..., :-1]) / dt
    states = [x_all, y_all, psi_all, v_x_all, v_y_all, psi_dot_all, a_x_all, a_y_all]
    return torch.stack([s[..., 1:] for s in states] + [psi_ddot], dim=-1)


def reference_yaw_rate(reference: Tensor, dt: float) -> Tensor:
    """[..., T, 1]: the yaw rate that carries the reference's yaw from step t to t + 1 (the last step repeats
    the one before), i.e. the yaw-rate state that follows the reference exactly."""
    rate = torch.diff(reference[..., 2], dim=-1) / dt
    last = rate[..., -1:] if rate.shape[-1] else torch.zeros_like(reference[..., :1, 2])
    return torch.cat([rate, last], dim=-1)[..., None]


def residuals(controls: Tensor, reference: Tensor, x0: Tensor, config: MPCConfig) -> Tensor:
    """Weighted residuals [..., T, 12] whose squared sum is the cost J (plus the table's jerk term)."""
    states = rollout(controls, x0, config.dt)
    previous_acc = torch.cat([x0[..., None, 6:8], states[..., :-1, 6:8]], dim=-2)
    jerk = (controls[..., :2] - previous_acc) / config.dt
    yaw_rate = states[..., 5:6]
    if config.yaw_rate_reference:
        yaw_rate = yaw_rate - reference_yaw_rate(reference, config.dt)
    raw = torch.cat(
        [states[..., :3] - reference, states[..., 6:8], yaw_rate, states[..., 8:9], controls, jerk],
        dim=-1,
    )
    return raw * raw.new_tensor(config.residual_scale())


def unwrap_yaw(reference: Tensor, x0: Tensor) -> Tensor:
    """The reference with its yaw made continuous from x0's yaw (steps of at most pi), so that a reference on
    another 2 pi branch than the state is not tracked the long way round. Identity for continuous input."""
    yaw = torch.cat([x0[..., None, 2], reference[..., 2]], dim=-1)
    steps = wrap_angle(yaw[..., 1:] - yaw[..., :-1])
    return torch.cat([reference[..., :2], (x0[..., None, 2] + steps.cumsum(dim=-1))[..., None]], dim=-1)


def cost(controls: Tensor, reference: Tensor, x0: Tensor, config: MPCConfig) -> Tensor:
    """J(U) per trajectory, shape [...]."""
    return residuals(controls, reference, x0, config).square().sum(dim=(-2, -1))


class MPCSmoother:
    """Turns reference trajectories (x, y, yaw of steps 1..T) into dynamically feasible state sequences."""

    def __init__(self, **overrides: object) -> None:
        """Keywords are MPCConfig's fields (an unknown one raises TypeError); bounds may come as lists."""
        self.config = mpc_config(**overrides)

    def smooth(self, reference: Tensor, x0: Tensor, solver: str = "batched") -> Tensor:
        """reference [B, T, 3], x0 [B, 9] (the state at step 0) -> states [B, T, 9] of steps 1..T."""
        reference, x0 = float32(reference), float32(x0)
        with full_precision(reference):
            return rollout(self.solve(reference, x0, solver), x0, self.config.dt)

    def solve(self, reference: Tensor, x0: Tensor, solver: str = "batched") -> Tensor:
        """Optimal controls [B, T, 3] for each reference. In float32 (or float64) with autocast off, under
        mixed precision too: bf16 Gauss-Newton matrices and Cholesky factors lose the controls' accuracy."""
        reference, x0 = float32(reference), float32(x0)
        with full_precision(reference):
            reference = unwrap_yaw(reference, x0)
            if solver == "batched":
                return self._solve_batched(reference, x0)
            if solver == "slsqp":
                return self._solve_slsqp(reference, x0)
        raise ValueError(f"unknown MPC solver {solver!r}: expected 'batched' or 'slsqp'")

    def _bounds(self, like: Tensor) -> tuple[Tensor, Tensor]:
        return like.new_tensor(self.config.u_min), like.new_tensor(self.config.u_max)

    def _step_bounds(self, controls: Tensor, x0: Tensor) -> tuple[Tensor, Tensor]:
        """The controls' bounds [B, T, 3] at ``controls``: the box, the yaw rate's narrowed to
        max_curvature |v| with v the speed each yaw-rate control acts over (step t + 1's, the rollout's); the box
        alone ([3], broadcast) without ``max_curvature``."""
        lower, upper = self._bounds(controls)
        if self.config.max_curvature is None:
            return lower, upper
        turn = self.config.max_curvature * rollout(controls, x0, self.config.dt)[..., 3].abs()
        lower, upper = lower.expand_as(controls).clone(), upper.expand_as(controls).clone()
        lower[..., 2] = torch.maximum(lower[..., 2], -turn)
        upper[..., 2] = torch.minimum(upper[..., 2], turn)
        return lower, upper

    # --- batched projected Gauss-Newton -------------------------------------------------------------------
    # Residual rows per step: x, y (the only ones nonlinear in the controls), then 10 rows that are linear in
    # the controls, so their Jacobian and its Gauss-Newton product are constants computed once per solve.
    def _linear_jacobian(self, steps: int, like: Tensor) -> Tensor:
        """d (residual rows 2..11) / d controls, [T*10, T*3]: identity, difference, cumulative-sum blocks."""
        dt = self.config.dt
        ones = like.new_ones(steps, steps)
        eye = torch.eye(steps, dtype=like.dtype, device=like.device)
        difference = (eye - torch.diag(ones.diagonal(-1), -1)) / dt  # (u_j - u_{j-1}) / dt
        heading = torch.tril(ones, -1) * dt  # psi_t moves with psi_dot controls of steps < t - 1
        jac = like.new_zeros(steps, 10, steps, CONTROL_DIM)
        for row, column, block in (
            (0, 2, heading),
            (1, 0, eye),
            (2, 1, eye),
            (3, 2, eye),
            (4, 2, difference),
            (5, 0, eye),
            (6, 1, eye),
            (7, 2, eye),
            (8, 0, difference),
            (9, 1, difference),
        ):
            jac[:, row, :, column] = block
        jac = jac * like.new_tensor(self.config.residual_scale()[2:])[:, None, None]
        return jac.reshape(steps * 10, steps * CONTROL_DIM)

    def _position_jacobian(self, controls: Tensor, x0: Tensor) -> Tensor:
        """d (x, y residual rows) / d controls, [B, T*2, T*3], in closed form. With j the control step:
        dx_t/da_j = dt^2 sum_{s=j+2}^{t-1} cos(psi_s),
        dx_t/dpsidot_j = -dt^2 sum_{s=j+2}^{t-1} v_s sin(psi_s), y alike with sin / cos; the a_y controls
        do not move the position."""
        num, steps, dt = controls.shape[0], controls.shape[1], self.config.dt
        states = torch.cat([x0[:, None], rollout(controls, x0, dt)], dim=1)  # steps 0..T
        psi, speed = states[..., 2], states[..., 3]
        reach = torch.tril(controls.new_ones(steps, steps), -2) * dt**2 * self.config.residual_scale()[0]

        def window(z: Tensor) -> Tensor:
            partial = torch.cumsum(z, dim=-1)
            return (partial[:, :steps, None] - partial[:, None, 1:]) * reach

        cos, sin = torch.cos(psi), torch.sin(psi)
        zeros = controls.new_zeros(num, steps, steps)
        d_x = torch.stack([window(cos), zeros, -window(speed * sin)], dim=-1)
        d_y = torch.stack([window(sin), zeros, window(speed * cos)], dim=-1)
        return torch.stack([d_x, d_y], dim=2).reshape(num, steps * 2, steps * CONTROL_DIM)

    def _newton_step(
        self, controls: Tensor, reference: Tensor, x0: Tensor, position_jac: Tensor, linear_jac: Tensor,
        lower: Tensor, upper: Tensor,
    ) -> Tensor:
        """Projected Newton direction (Bertsekas): the Gauss-Newton system restricted to the controls not held
        at a bound (``lower`` / ``upper``: ``_step_bounds`` at ``controls``), zero on the held ones.
        Differentiable in reference and x0 through the residuals."""
        u = controls.flatten(1)
        lo, hi = lower.expand_as(controls).flatten(1), upper.expand_as(controls).flatten(1)
        r = residuals(controls, reference, x0, self.config)
        grad = (position_jac.mT @ r[..., :2].flatten(1)[..., None])[..., 0] + r[..., 2:].flatten(
            1
        ) @ linear_jac
        tol = 1e-6
        active = ((u <= lo + tol) & (grad > 0)) | ((u >= hi - tol) & (grad < 0))
        free = (~active).to(u.dtype)
        hessian = (
            (position_jac.mT @ position_jac + linear_jac.T @ linear_jac) * free[:, :, None] * free[:, None, :]
        )
        hessian = hessian + torch.diag_embed(1.0 - free + self.config.damping)
        # The damped system is positive definite for finite inputs; a non-finite reference (a corrupt batch, a
        # diverged network) gives a NaN factor instead of an exception, so the loss is NaN and the step skipped.
        factor = torch.linalg.cholesky_ex(hessian).L
        step = -torch.cholesky_solve((grad * free)[..., None], factor)[..., 0]
        return step.view_as(controls)

    def _solve_batched(self, reference: Tensor, x0: Tensor) -> Tensor:
        lower, upper = self._bounds(reference)
        alphas = reference.new_tensor(_LINE_SEARCH_STEPS)[:, None, None, None]
        linear_jac = self._linear_jacobian(reference.shape[1], reference)
        with torch.no_grad():
            ref, state0 = reference.detach(), x0.detach()
            # the line search evaluates every step length at once
            trial_ref = ref.expand(len(alphas), *ref.shape)
            trial_state0 = state0.expand(len(alphas), *x0.shape)
            controls = reference.new_zeros(reference.shape[:-1] + (CONTROL_DIM,)).clamp(lower, upper)
            for _ in range(self.config.iterations):
                jac = self._position_jacobian(controls, state0)
                low, high = self._step_bounds(controls, state0)  # the box, or its speed-dependent yaw rate
                step = self._newton_step(controls, ref, state0, jac, linear_jac, low, high)
                trials = torch.maximum(torch.minimum(controls + alphas * step, high), low)
                best = cost(trials, trial_ref, trial_state0, self.config).argmin(dim=0)
                controls = trials[best, torch.arange(controls.shape[0], device=controls.device)]
            # The bounds at the final speeds, which the last step moved (the yaw rate moves no speed, so clamping
            # it leaves them exact for the implicit step too); the box alone without max_curvature.
            low, high = self._step_bounds(controls, state0)
            if self.config.max_curvature is not None:
                controls = torch.maximum(torch.minimum(controls, high), low)
        if not (reference.requires_grad or x0.requires_grad):
            return controls
        # Implicit gradient: the Newton step vanishes at the optimum, so adding (step - step.detach()) keeps
        # the value and gives d controls / d theta = -H_free^-1 J^T d r / d theta (zero for controls at a
        # bound).
        with torch.no_grad():
            jac = self._position_jacobian(controls, state0)
        step = self._newton_step(controls, reference, x0, jac, linear_jac, low, high)
        return controls + step - step.detach()

    # --- SLSQP reference -----------------------------------------------------------------------------------
    def _solve_slsqp(self, reference: Tensor, x0: Tensor) -> Tensor:
        if self.config.max_curvature is not None:
            raise ValueError("mpc.max_curvature bounds the yaw rate by the speed in the batched solver only "
                             "(mpc.solver=batched)")
        references = reference.detach().cpu().double().numpy()
        states0 = x0.detach().cpu().double().numpy()
        steps = references.shape[1]
        bounds = Bounds(np.tile(self.config.u_min, steps), np.tile(self.config.u_max, steps))
        options = {"maxiter": self.config.slsqp_maxiter, "ftol": self.config.slsqp_ftol}
        solutions = [
            minimize(
                self._slsqp_objective,
                np.clip(np.zeros(steps * CONTROL_DIM), bounds.lb, bounds.ub),  # the batched solver's start
                args=(ref, state0),
                jac=True,
                method="SLSQP",
                bounds=bounds,
                options=options,
            ).x
            for ref, state0 in zip(references, states0, strict=True)
        ]
        return torch.from_numpy(np.stack(solutions)).view(-1, steps, CONTROL_DIM).to(reference)

    def _slsqp_objective(
        self, u: np.ndarray, reference: np.ndarray, x0: np.ndarray
    ) -> tuple[float, np.ndarray]:
        """J and its exact gradient (autograd of the same cost), also when called under no_grad/inference."""
        with torch.inference_mode(False), torch.enable_grad():
            controls = torch.from_numpy(u).view(-1, CONTROL_DIM).requires_grad_()
            value = cost(controls, torch.from_numpy(reference), torch.from_numpy(x0), self.config)
            (grad,) = torch.autograd.grad(value, controls)
        return value.item(), grad.numpy().ravel()

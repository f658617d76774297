"""CCIL's LQR smoother (modules/lqr.py) against a direct least-squares solve of the same problem written here
independently: the 9-state chain of integrators stepped by hand in numpy, the stacked weighted residuals as a
linear function of the controls (built from impulse responses), numpy's lstsq; and its gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from modules.lqr import LQRSmoother, chain_state
from modules.mpc import MPCConfig

DT = 0.2


def step(state: np.ndarray, jerk: np.ndarray, dt: float) -> np.ndarray:
    """One zero-order-hold step of [x, y, psi, x', y', psi', x'', y'', psi''] under jerks [3], written out."""
    p, v, a = state[0:3], state[3:6], state[6:9]
    return np.concatenate([p + dt * v + dt**2 / 2 * a + dt**3 / 6 * jerk, v + dt * a + dt**2 / 2 * jerk,
                           a + dt * jerk])


def simulate(s0: np.ndarray, jerks: np.ndarray, dt: float) -> np.ndarray:
    states, s = [], s0
    for u in jerks:
        s = step(s, u, dt)
        states.append(s)
    return np.stack(states)


def direct_solve(reference: np.ndarray, s0: np.ndarray, cfg: MPCConfig, yaw_rate_target: np.ndarray):
    """argmin over the controls [T, 3] of the stacked weighted residuals, by lstsq: (controls, states)."""
    steps = len(reference)
    w = np.array([cfg.pos_w, cfg.pos_w, cfg.yaw_w, 0.0, 0.0, cfg.yaw_vel_w, cfg.acc_w, cfg.acc_w, cfg.yaw_acc_w])
    target = np.zeros((steps, 9))
    target[:, :3] = reference
    target[:, 5] = yaw_rate_target

    def residual(jerks: np.ndarray, s_start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        states = simulate(s_start, jerks, DT)
        return np.concatenate([(np.sqrt(w) * (states - goal)).ravel(), math.sqrt(cfg.control_w) * jerks.ravel()])

    free = residual(np.zeros((steps, 3)), s0, target)  # residual at zero controls
    columns = []
    for j in range(steps * 3):  # linear in the controls: one column per unit control, from zero state and target
        unit = np.zeros(steps * 3)
        unit[j] = 1.0
        columns.append(residual(unit.reshape(steps, 3), np.zeros(9), np.zeros((steps, 9))))
    matrix = np.stack(columns, axis=1)
    controls = np.linalg.lstsq(matrix, -free, rcond=None)[0].reshape(steps, 3)
    return controls, simulate(s0, controls, DT)


def random_problem(rows: int, steps: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    speed = 3.0 + 10.0 * torch.rand(rows, 1, generator=g)
    s = speed * DT * torch.arange(1, steps + 1)
    yaw = 0.03 * s * torch.randn(rows, 1, generator=g)
    reference = torch.stack([s, 0.01 * s.square(), yaw], dim=-1) + 0.3 * torch.randn(rows, steps, 3, generator=g)
    x0 = torch.randn(rows, 9, generator=g) * torch.tensor([0.5, 0.5, 0.1, 2.0, 0.3, 0.1, 1.0, 0.5, 0.1])
    x0[:, 3] += speed[:, 0]
    return reference.double(), x0.double()


@pytest.mark.parametrize("yaw_rate_reference", [True, False])
def test_lqr_matches_a_direct_least_squares_solve(yaw_rate_reference):
    overrides = {"dt": DT, "pos_w": 1.0, "yaw_w": 2.0, "acc_w": 0.1, "yaw_vel_w": 0.3, "yaw_acc_w": 0.05,
                 "control_w": 0.01, "yaw_rate_reference": yaw_rate_reference, "u_min": [-1, -1, -1]}
    smoother = LQRSmoother(**overrides)
    reference, x0 = random_problem(5, 15, 0)
    controls, states = smoother.solve(reference, x0)
    assert controls.shape == (5, 15, 3) and states.shape == (5, 15, 9)
    for b in range(5):
        ref, x = reference[b].numpy(), x0[b].numpy()
        c, s = math.cos(x[2]), math.sin(x[2])
        rot = np.array([[c, -s], [s, c]])  # the body-frame velocity and acceleration into the sample frame
        s0 = np.array([x[0], x[1], x[2], *(rot @ x[3:5]), x[5], *(rot @ x[6:8]), x[8]])
        rate = np.diff(ref[:, 2]) / DT
        yaw_rate = np.append(rate, rate[-1]) if yaw_rate_reference else np.zeros(15)
        want_controls, want_states = direct_solve(ref, s0, smoother.config, yaw_rate)
        np.testing.assert_allclose(controls[b].numpy(), want_controls, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(states[b].numpy(), want_states, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(chain_state(x0[b]).numpy(), s0, atol=1e-12)


def test_lqr_tracks_a_drivable_reference_exactly_without_costs_on_motion():
    """A reference that the chain of integrators drives from x0 with zero jerk, weights only on tracking and
    effort: the optimum is that motion (the reference's own yaw rate as the yaw-rate target)."""
    x0 = torch.tensor([[0.0, 0.0, 0.0, 8.0, 1.0, 0.1, 0.5, -0.2, 0.0]], dtype=torch.float64)
    s0 = chain_state(x0)[0].numpy()
    reference = torch.from_numpy(simulate(s0, np.zeros((15, 3)), DT)[None, :, :3])
    smoother = LQRSmoother(acc_w=0.0, yaw_acc_w=0.0, yaw_vel_w=0.0, control_w=1e-3)
    states = smoother.smooth(reference, x0)
    torch.testing.assert_close(states[..., :3], reference, atol=1e-8, rtol=0)


def test_lqr_unwraps_the_reference_yaw_from_the_state():
    """A reference on the other 2 pi branch is tracked the short way round (the MPC's unwrap_yaw)."""
    reference, x0 = random_problem(3, 15, 1)
    x0[:, 2] = math.pi - 0.05
    reference[..., 2] = math.pi - 0.05 + 0.01 * torch.arange(15)
    shifted = reference.clone()
    shifted[..., 2] -= 2 * math.pi
    smoother = LQRSmoother()
    torch.testing.assert_close(smoother.smooth(shifted, x0), smoother.smooth(reference, x0))


def test_lqr_is_differentiable_in_the_reference_and_the_state():
    reference, x0 = random_problem(2, 6, 2)
    smoother = LQRSmoother()
    assert torch.autograd.gradcheck(lambda r, x: smoother.smooth(r, x), (reference.requires_grad_(),
                                                                         x0.requires_grad_()))
    reference32 = reference.detach().float().requires_grad_()
    states = smoother.smooth(reference32, x0.detach().float())
    assert states.dtype == torch.float32
    states[..., :3].square().sum().backward()
    assert torch.isfinite(reference32.grad).all() and reference32.grad.abs().sum() > 0

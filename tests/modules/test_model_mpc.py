"""MPC smoother against a step-by-step transcription of the paper's dynamics and cost."""

from __future__ import annotations

import math

import pytest
import torch
from torch.func import jacfwd, vmap

from modules.mpc import MPCConfig, MPCSmoother, cost, residuals, rollout
from pipelines.tools.mpc_bench import random_references, run_benchmark

CONFIG = MPCConfig()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def paper_step(state: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """Methods, "MPC-Based Trajectory Refinement": x_{t+1} = f(x_t, u_t), one step, unbatched."""
    x, y, psi, v_x, v_y, psi_dot, a_x, a_y, _ = state.tolist()
    u_ax, u_ay, u_psi = u.tolist()
    return torch.tensor(
        [
            x + v_x * math.cos(psi) * dt,
            y + v_x * math.sin(psi) * dt,
            psi + psi_dot * dt,
            v_x + a_x * dt,
            v_y + a_y * dt,
            u_psi,
            u_ax,
            u_ay,
            (u_psi - psi_dot) / dt,
        ],
        dtype=torch.float64,
    )


def paper_cost(
    controls: torch.Tensor, reference: torch.Tensor, x0: torch.Tensor, c: MPCConfig
) -> torch.Tensor:
    """J = sum_t (x_{t+1} - x_ref)^T Q (x_{t+1} - x_ref) + u_t^T R u_t, plus the table's jerk term; x_ref's yaw
    rate is the reference yaw's step-to-step rate (the last step's repeated) or 0 (``yaw_rate_reference``)."""
    q = torch.diag(
        torch.tensor(
            [c.pos_w, c.pos_w, c.yaw_w, 0, 0, c.yaw_vel_w, c.acc_w, c.acc_w, c.yaw_acc_w], dtype=torch.float64
        )
    )
    r = torch.diag(torch.tensor([c.control_w, c.control_w, c.yaw_control_w], dtype=torch.float64))
    total, state = 0.0, x0
    for t in range(controls.shape[0]):
        u = controls[t]
        # the state recursion kept differentiable (paper_step is for checking values)
        x, y, psi, v_x, v_y, psi_dot, a_x, a_y, _ = state
        nxt = torch.stack(
            [
                x + v_x * torch.cos(psi) * c.dt,
                y + v_x * torch.sin(psi) * c.dt,
                psi + psi_dot * c.dt,
                v_x + a_x * c.dt,
                v_y + a_y * c.dt,
                u[2],
                u[0],
                u[1],
                (u[2] - psi_dot) / c.dt,
            ]
        )
        steps = reference.shape[0]
        if not c.yaw_rate_reference or steps == 1:
            rate = 0.0
        elif t + 1 < steps:
            rate = (reference[t + 1, 2] - reference[t, 2]) / c.dt
        else:
            rate = (reference[t, 2] - reference[t - 1, 2]) / c.dt
        x_ref = torch.zeros(9, dtype=nxt.dtype)
        x_ref[:3], x_ref[5] = reference[t], rate
        error = nxt - x_ref
        jerk = (u[:2] - state[6:8]) / c.dt
        total = total + error @ q.to(error) @ error + u @ r.to(u) @ u + c.jerk_w * jerk.square().sum()
        state = nxt
    return total


def references(num: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    return random_references(num, 15, CONFIG, torch.Generator().manual_seed(seed))


def demanding_references() -> tuple[torch.Tensor, torch.Tensor]:
    """References no in-bound control can follow: a hard stop from 15 m/s, a launch, a sharp turn."""
    t = torch.arange(1, 16, dtype=torch.float64) * CONFIG.dt
    x0 = torch.zeros(3, 9, dtype=torch.float64)
    x0[:2, 3] = torch.tensor([15.0, 0.0])
    x0[2, 3] = 8.0
    stop = torch.stack([torch.full_like(t, 1.0), 0 * t, 0 * t], -1)
    launch = torch.stack([5.0 * t**2, 0 * t, 0 * t], -1)
    turn = torch.stack([8.0 * torch.sin(t), 8.0 * (1 - torch.cos(t)), 2.0 * t], -1)
    return torch.stack([stop, launch, turn]), x0


def test_rollout_satisfies_the_paper_dynamics_and_bounds() -> None:
    reference, x0 = demanding_references()
    states = MPCSmoother().smooth(reference, x0)
    lower, upper = torch.tensor(CONFIG.u_min), torch.tensor(CONFIG.u_max)
    previous = x0
    for t in range(states.shape[1]):
        controls = states[:, t, [6, 7, 5]]  # a_{t+1} = u_a,t and psi_dot_{t+1} = u_psi,t
        assert ((controls >= lower.double() - 1e-9) & (controls <= upper.double() + 1e-9)).all()
        for b in range(states.shape[0]):
            assert torch.allclose(states[b, t], paper_step(previous[b], controls[b], CONFIG.dt), atol=1e-9)
        previous = states[:, t]
    at_bound = torch.isclose(states[..., [6, 7, 5]], lower.double()) | torch.isclose(
        states[..., [6, 7, 5]], upper.double()
    )
    assert at_bound.any()  # the references do push the controls to their bounds


@pytest.mark.parametrize("yaw_rate_reference", [True, False])
def test_cost_matches_the_paper(yaw_rate_reference: bool) -> None:
    config = MPCConfig(yaw_rate_reference=yaw_rate_reference)
    reference, x0 = references(3, 0)
    controls = torch.randn(3, 15, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    expected = torch.stack([paper_cost(controls[b], reference[b], x0[b], config) for b in range(3)])
    assert torch.allclose(cost(controls, reference, x0, config), expected, rtol=1e-10)


@pytest.mark.parametrize("yaw_rate_reference", [True, False])
def test_constant_curvature_is_tracked_without_a_steady_state_bias(yaw_rate_reference: bool) -> None:
    # The ring road's arc (radius 50 m at 1 m/s, 5 steps of 0.2 s), the state on it with its speed and yaw
    # rate: with the yaw rate penalised against the reference's the smoother turns as the arc does; against 0
    # it under-turns (the 0.0174 vs 0.0200 rad per second the ring-road issue measured).
    v, radius, dt = 1.0, 50.0, CONFIG.dt
    angle = v / radius * dt * torch.arange(1, 6, dtype=torch.float64)
    reference = torch.stack([radius * torch.sin(angle), radius * (1 - torch.cos(angle)), angle], -1)[None]
    x0 = torch.zeros(1, 9, dtype=torch.float64)
    x0[0, 3], x0[0, 5] = v, v / radius
    states = MPCSmoother(yaw_rate_reference=yaw_rate_reference, iterations=8).smooth(reference, x0, "batched")
    turned = float(states[0, -1, 2] / angle[-1])
    if yaw_rate_reference:
        assert turned == pytest.approx(1.0, abs=0.02)
    else:
        assert turned < 0.9


@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")  # inside torch.func
def test_closed_form_jacobian_matches_autodiff() -> None:
    reference, x0 = references(4, 1)
    controls = torch.randn(4, 15, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    smoother = MPCSmoother()

    def flat(u: torch.Tensor, ref: torch.Tensor, state0: torch.Tensor) -> torch.Tensor:
        return residuals(u.view(15, 3), ref, state0, CONFIG).reshape(-1)

    expected = vmap(jacfwd(flat))(controls.flatten(1), reference, x0).view(4, 15, 12, 45)
    assert torch.allclose(
        smoother._position_jacobian(controls, x0).view(4, 15, 2, 45), expected[:, :, :2], atol=1e-12
    )
    assert torch.allclose(
        smoother._linear_jacobian(15, controls).view(15, 10, 45), expected[:, :, 2:], atol=1e-12
    )


def test_batched_solution_is_a_constrained_optimum_of_the_paper_cost() -> None:
    reference, x0 = demanding_references()
    controls = MPCSmoother().solve(reference, x0).detach()
    lower, upper = torch.tensor(CONFIG.u_min).double(), torch.tensor(CONFIG.u_max).double()
    for b in range(3):
        u = controls[b].clone().requires_grad_()
        (grad,) = torch.autograd.grad(paper_cost(u, reference[b], x0[b], CONFIG), u)
        # KKT for box constraints: zero gradient on free controls, pointing outwards on active ones
        projected = torch.where(torch.isclose(u, lower) & (grad > 0), 0.0, grad)
        projected = torch.where(torch.isclose(u, upper) & (grad < 0), 0.0, projected)
        assert projected.abs().max() < 1e-5 * max(1.0, grad.abs().max().item())


def test_batched_and_slsqp_agree() -> None:
    reference, x0 = references(6, 2)
    reference = torch.cat([reference, demanding_references()[0]])
    x0 = torch.cat([x0, demanding_references()[1]])
    smoother = MPCSmoother()
    batched = smoother.solve(reference.float(), x0.float()).double()
    with torch.inference_mode():  # as in a Lightning validation step
        slsqp = smoother.solve(reference, x0, solver="slsqp")
    ratio = cost(batched, reference, x0, CONFIG) / cost(slsqp, reference, x0, CONFIG)
    assert (ratio < 1.001).all() and (ratio > 0.99).all()
    assert torch.allclose(rollout(batched, x0, CONFIG.dt), rollout(slsqp, x0, CONFIG.dt), atol=0.05)


def test_implicit_gradient_matches_finite_differences() -> None:
    reference, x0 = references(1, 3)
    smoother = MPCSmoother(iterations=10)
    weights = torch.randn(1, 15, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    reference.requires_grad_()
    (grad,) = torch.autograd.grad((smoother.smooth(reference, x0) * weights).sum(), reference)
    eps = 1e-5
    shifts = eps * torch.eye(45, dtype=torch.float64).view(45, 15, 3)
    plus = smoother.smooth(reference.detach() + shifts, x0.expand(45, 9))
    minus = smoother.smooth(reference.detach() - shifts, x0.expand(45, 9))
    numeric = ((plus - minus) * weights).sum(dim=(1, 2)).view(15, 3) / (2 * eps)
    # Gauss-Newton implicit gradient: exact up to the residual curvature terms it drops
    cosine = torch.nn.functional.cosine_similarity(grad.flatten(), numeric.flatten(), dim=0)
    assert cosine > 0.99
    assert (grad - numeric).norm() < 0.1 * numeric.norm()


def test_deterministic_and_rejects_unknown_settings() -> None:
    reference, x0 = references(8, 4)
    smoother = MPCSmoother()
    assert torch.equal(smoother.smooth(reference, x0), smoother.smooth(reference, x0))
    with pytest.raises(TypeError):
        MPCSmoother(wheelbase=3.0)
    with pytest.raises(ValueError):
        smoother.smooth(reference, x0, solver="ipopt")


def test_benchmark_reports_its_fields() -> None:
    result = run_benchmark(batch=2, samples=2, repeats=1)
    assert {"batched_seconds", "slsqp_seconds", "speedup", "cost_ratio_median"} <= result.keys()
    assert result["trajectories"] == 4 and result["cost_ratio_median"] < 1.01


def test_reference_yaw_on_another_branch_is_tracked_the_short_way() -> None:
    reference, x0 = references(4, 5)
    x0[:, 2] = math.pi - 0.05
    reference[..., 2] = x0[:, None, 2] + 0.02 * torch.arange(1, 16, dtype=torch.float64)  # crosses +pi
    smoother = MPCSmoother()
    wrapped = reference.clone()
    wrapped[..., 2] = torch.atan2(torch.sin(reference[..., 2]), torch.cos(reference[..., 2]))
    assert (wrapped[..., 2] < 0).any()
    assert torch.allclose(smoother.smooth(wrapped, x0), smoother.smooth(reference, x0), atol=1e-6)


def test_with_a_curvature_bound_a_stopped_ego_does_not_turn_in_place() -> None:
    # A stopped ego whose reference turns on the spot by 0.6 rad over 3 s (the Lyft stops' "turning in place"):
    # the paper's model follows the yaw with the yaw rate alone; with max_curvature every yaw-rate state obeys
    # |psi_dot_t| <= kappa |v_x,t| (psi_t+1 = psi_t + dt psi_dot_t while the ego moves dt v_x,t: the paper's
    # step), so the yaw can turn only as far as the ego moves.
    t = torch.arange(1, 16, dtype=torch.float64) * CONFIG.dt
    reference = torch.stack([0 * t, 0 * t, 0.2 * t], -1)[None]
    x0 = torch.zeros(1, 9, dtype=torch.float64)
    free = MPCSmoother().smooth(reference, x0)
    bounded = MPCSmoother(max_curvature=0.2).smooth(reference, x0)
    assert float(free[0, -1, 2]) > 0.4
    assert (bounded[0, :, 5].abs() <= 0.2 * bounded[0, :, 3].abs() + 1e-9).all()
    travelled = float((bounded[0, 1:, :2] - bounded[0, :-1, :2]).norm(dim=-1).sum() + bounded[0, 0, :2].norm())
    assert abs(float(bounded[0, -1, 2])) <= 0.2 * travelled + 1e-6
    assert abs(float(bounded[0, -1, 2])) < 0.1


def test_a_curvature_bound_that_does_not_bind_changes_nothing() -> None:
    # The ring's arc at 1 m/s needs 0.02 rad/m, far below 0.2: the same states with and without the bound.
    v, radius, dt = 1.0, 50.0, CONFIG.dt
    angle = v / radius * dt * torch.arange(1, 6, dtype=torch.float64)
    reference = torch.stack([radius * torch.sin(angle), radius * (1 - torch.cos(angle)), angle], -1)[None]
    x0 = torch.zeros(1, 9, dtype=torch.float64)
    x0[0, 3], x0[0, 5] = v, v / radius
    assert torch.allclose(MPCSmoother(max_curvature=0.2).smooth(reference, x0), MPCSmoother().smooth(reference, x0),
                          atol=1e-12)
    with pytest.raises(ValueError, match="max_curvature bounds the yaw rate by the speed in the batched solver"):
        MPCSmoother(max_curvature=0.2).smooth(reference, x0, "slsqp")

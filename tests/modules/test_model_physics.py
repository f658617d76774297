"""Sector constraint and NMS sampling against transcriptions of the appendix's steps."""

from __future__ import annotations

import math

import pytest
import torch

from modules.physics import (
    SectorConstraint,
    TrajectorySampler,
    nms_sampling,
    sector_constraint,
    sector_constraint_per_step,
)

R_MAX, THETA_MAX = 10.0, math.pi / 4


def appendix_sector(
    point: list[float], ego: list[float], psi: float, r_max: float = R_MAX, theta_max: float = THETA_MAX
) -> tuple[float, float]:
    """Appendix "Sector Boundary Application" (a)-(e), one point, in plain floats."""
    dx = (point[0] - ego[0]) * math.cos(psi) + (point[1] - ego[1]) * math.sin(psi)
    dy = -(point[0] - ego[0]) * math.sin(psi) + (point[1] - ego[1]) * math.cos(psi)
    d, alpha = math.sqrt(dx * dx + dy * dy), math.atan2(dy, dx)
    d, alpha = min(d, r_max), min(max(alpha, -theta_max), theta_max)
    ex, ey = d * math.cos(alpha), d * math.sin(alpha)
    return ego[0] + ex * math.cos(psi) - ey * math.sin(psi), ego[1] + ex * math.sin(psi) + ey * math.cos(psi)


def random_points(
    seed: int, batch: int = 8, steps: int = 15
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    origin = 5 * torch.randn(batch, 2, generator=g, dtype=torch.float64)
    heading = math.pi * (2 * torch.rand(batch, generator=g, dtype=torch.float64) - 1)
    points = origin[:, None] + 12 * torch.randn(batch, steps, 2, generator=g, dtype=torch.float64)
    return points, origin, heading


def polar(
    points: torch.Tensor, origin: torch.Tensor, heading: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    offset = points - origin[:, None]
    angle = torch.atan2(offset[..., 1], offset[..., 0]) - heading[:, None]
    return offset.norm(dim=-1), torch.atan2(torch.sin(angle), torch.cos(angle))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sector_matches_appendix(seed: int) -> None:
    points, origin, heading = random_points(seed)
    out = sector_constraint(points, origin, heading, R_MAX, THETA_MAX)
    for b in range(points.shape[0]):
        for t in range(points.shape[1]):
            expected = appendix_sector(points[b, t].tolist(), origin[b].tolist(), heading[b].item())
            assert out[b, t].tolist() == pytest.approx(expected, abs=1e-9)


def test_sector_inside_unchanged_outside_on_boundary_idempotent() -> None:
    points, origin, heading = random_points(3, batch=32)
    out = sector_constraint(points, origin, heading, R_MAX, THETA_MAX)
    radius, angle = polar(points, origin, heading)
    inside = (radius <= R_MAX) & (angle.abs() <= THETA_MAX)
    assert inside.any() and (~inside).any()
    assert torch.equal(out[inside], points[inside])
    new_radius, new_angle = polar(out, origin, heading)
    assert (new_radius <= R_MAX + 1e-9).all() and (new_angle.abs() <= THETA_MAX + 1e-9).all()
    on_boundary = ((new_radius - R_MAX).abs() < 1e-9) | ((new_angle.abs() - THETA_MAX).abs() < 1e-9)
    assert on_boundary[~inside].all()
    assert torch.allclose(sector_constraint(out, origin, heading, R_MAX, THETA_MAX), out, atol=1e-12)


def test_sector_gradient_finite_at_the_origin() -> None:
    origin, heading = torch.zeros(1, 2), torch.zeros(1)
    points = torch.tensor([[[0.0, 0.0], [-3.0, 0.0], [30.0, 1.0]]], requires_grad=True)
    sector_constraint(points, origin, heading, R_MAX, THETA_MAX).sum().backward()
    assert torch.isfinite(points.grad).all()
    assert torch.equal(points.grad[0, 0], torch.ones(2))  # inside: identity


def test_sector_per_step_chains_previous_points() -> None:
    g = torch.Generator().manual_seed(4)
    trajectory = torch.cat(
        [3 * torch.randn(4, 15, 2, generator=g).cumsum(1), torch.randn(4, 15, 1, generator=g)], -1
    )
    origin, heading = torch.zeros(4, 2), torch.zeros(4)
    out = sector_constraint_per_step(trajectory, origin, heading, 2.0, THETA_MAX)
    previous, previous_heading = origin.double(), heading.double()
    for t in range(15):
        for b in range(4):
            expected = appendix_sector(
                trajectory[b, t, :2].tolist(), previous[b].tolist(), previous_heading[b].item(), 2.0
            )
            assert out[b, t, :2].tolist() == pytest.approx(expected, abs=1e-4)
        previous, previous_heading = out[:, t, :2].double(), trajectory[:, t, 2].double()
    assert torch.equal(out[..., 2], trajectory[..., 2])


def test_sector_config_switch() -> None:
    trajectories = torch.tensor([[[[20.0, 20.0, 0.3]] * 15]])  # [N=1, S=1, T, 3]
    x0 = torch.zeros(1, 9)
    assert torch.equal(SectorConstraint(enabled=False)(trajectories, x0), trajectories)
    out = SectorConstraint(r_max=10.0)(trajectories, x0)
    assert torch.allclose(out[..., :2].norm(dim=-1), torch.tensor(10.0))
    assert torch.equal(out[..., 2], trajectories[..., 2])


# --- NMS ---------------------------------------------------------------------------------------------------
def appendix_nms(
    candidates: list[tuple[torch.Tensor, float]], num_samples: int, threshold: float
) -> list[int]:
    """Appendix NMS steps (b)-(d) on a list of (trajectory, pi); returns indices into the list."""
    order = sorted(range(len(candidates)), key=lambda i: -candidates[i][1])  # stable: ties keep list order
    selected: list[int] = []
    while len(selected) < num_samples and order:
        best = order.pop(0)
        selected.append(best)
        end = candidates[best][0][-1, :2]
        order = [i for i in order if (candidates[i][0][-1, :2] - end).norm() > threshold]
    return selected + [selected[0]] * (num_samples - len(selected))


def mixture(seed: int, batch: int = 5, modes: int = 6, steps: int = 15, spread: float = 2.0):
    g = torch.Generator().manual_seed(seed)
    mu = spread * torch.randn(batch, modes, steps, 3, generator=g).cumsum(2)
    sigma = 0.5 * torch.rand(batch, modes, steps, 3, generator=g)
    pi = torch.softmax(torch.randn(batch, modes, generator=g), dim=-1)
    return mu, sigma, pi


@pytest.mark.parametrize("spread", [0.05, 0.3, 2.0])
def test_nms_matches_appendix_on_mode_means(spread: float) -> None:
    mu, _, pi = mixture(0, spread=spread)
    sigma = torch.zeros_like(
        mu
    )  # samples are the means (up to the 1e-6 floor): the selection is deterministic
    trajectories, probs = nms_sampling(mu, sigma, pi, 6, 1.4, 1, torch.Generator().manual_seed(0))
    for b in range(mu.shape[0]):
        candidates = [(mu[b, k], pi[b, k].item()) for k in range(mu.shape[1])]
        expected = appendix_nms(candidates, 6, 1.4)
        assert torch.allclose(trajectories[b], mu[b, expected], atol=1e-4)
        assert torch.equal(probs[b], pi[b, expected])


def test_nms_kept_far_apart_sorted_inherited_and_padded() -> None:
    mu, sigma, pi = mixture(1, batch=16, spread=0.4)
    trajectories, probs = nms_sampling(mu, sigma, pi, 6, 1.4, 4, torch.Generator().manual_seed(1))
    assert trajectories.shape == (16, 6, 15, 3) and probs.shape == (16, 6)
    padded_rows = 0
    for b in range(16):
        padded = (trajectories[b] == trajectories[b, :1]).flatten(1).all(1)
        padded[0] = False
        kept = trajectories[b, ~padded]
        end = kept[:, -1, :2]
        distance = (end[:, None] - end[None]).norm(dim=-1) + torch.eye(len(kept)) * 1e9
        assert (distance > 1.4).all()
        assert all(any(torch.isclose(p, pi[b]).tolist()) for p in probs[b])  # inherited from a mode
        assert probs[b, 0] == pi[b].max()
        kept_probs = probs[b, ~padded]
        assert (kept_probs[1:] <= kept_probs[:-1]).all()  # sorted
        assert (probs[b, padded] == probs[b, 0]).all()  # padding duplicates the most probable
        padded_rows += int(padded.any())
    assert padded_rows > 0  # the padding branch is exercised


def test_nms_all_endpoints_together_pads_with_most_probable() -> None:
    mu = torch.zeros(2, 6, 15, 3)
    pi = torch.softmax(torch.arange(6.0).repeat(2, 1), -1)
    trajectories, probs = nms_sampling(mu, torch.full_like(mu, 1e-3), pi, 6, 1.4, 3)
    assert torch.equal(probs, pi[:, -1:].expand(2, 6))
    assert torch.equal(trajectories, trajectories[:, :1].expand_as(trajectories))


def test_nms_vectorised_rows_independent_and_seeded() -> None:
    mu, _, pi = mixture(2, spread=0.3)
    sigma = torch.zeros_like(mu)
    batched, _ = nms_sampling(mu, sigma, pi, 6, 1.4, 2)
    for b in range(mu.shape[0]):
        single, _ = nms_sampling(mu[b : b + 1], sigma[b : b + 1], pi[b : b + 1], 6, 1.4, 2)
        assert torch.allclose(batched[b], single[0], atol=1e-4)
    mu, sigma, pi = mixture(3)
    first = nms_sampling(mu, sigma, pi, 6, 1.4, 4, torch.Generator().manual_seed(7))
    second = nms_sampling(mu, sigma, pi, 6, 1.4, 4, torch.Generator().manual_seed(7))
    assert all(torch.equal(a, b) for a, b in zip(first, second, strict=True))


def test_nms_reparameterised_gradients() -> None:
    mu, sigma, pi = mixture(4)
    mu.requires_grad_(), sigma.requires_grad_(), pi.requires_grad_()
    trajectories, probs = nms_sampling(mu, sigma, pi, 6, 1.4, 4)
    (trajectories.square().sum() + probs.sum()).backward()
    assert mu.grad.abs().sum() > 0 and sigma.grad.abs().sum() > 0 and pi.grad.abs().sum() > 0


def test_sampler_without_nms_gives_sorted_mode_means() -> None:
    mu, sigma, pi = mixture(5)
    trajectories, probs = TrajectorySampler(enabled=False)(mu, sigma, pi)
    order = pi.argsort(dim=1, descending=True)
    assert torch.equal(probs, pi.gather(1, order))
    assert torch.equal(trajectories, mu[torch.arange(5)[:, None], order])

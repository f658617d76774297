"""The lane anchor against hand geometry: along a straight lane and past its end, along a circular arc (the
analytic circle within the polyline's chord error), the lane chosen by distance and heading, no lane too far
away; and the head's means around it do not turn with the ego's heading."""

from __future__ import annotations

import math

import numpy as np
import torch

from modules.lane_anchor import lane_anchor
from modules.mixture_head import VariationalMixtureHead


def state(x: float, y: float, psi: float, speed: float) -> torch.Tensor:
    x0 = torch.zeros(1, 9)
    x0[0, :4] = torch.tensor([x, y, psi, speed])
    return x0


def lanes_of(*polylines: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    centre = torch.tensor(np.stack(polylines), dtype=torch.float32)[None]
    return centre, torch.ones(1, len(polylines), dtype=torch.bool)


def straight(y: float, x_from: float, x_to: float) -> np.ndarray:
    return np.column_stack([np.linspace(x_from, x_to, 20), np.full(20, y)])


def test_along_a_straight_lane_and_straight_on_past_its_end():
    anchor, found = lane_anchor(*lanes_of(straight(1.0, -10.0, 30.0)), state(0.0, 0.5, 0.1, 20.0), 15, 0.2)
    t = 0.2 * np.arange(1, 16)
    assert bool(found[0])
    np.testing.assert_allclose(anchor[0, :, 0], 20.0 * t, atol=1e-4)  # from the foot point x = 0; past x = 30 too
    np.testing.assert_allclose(anchor[0, :, 1:], np.tile([1.0, 0.0], (15, 1)), atol=1e-5)


def test_along_a_circular_arc():
    radius, speed = 20.0, 8.0
    theta = np.linspace(-math.pi / 2, 0.0, 20)  # a left turn: centre (0, 20), from (0, 0) heading +x
    arc = np.column_stack([radius * np.cos(theta), radius + radius * np.sin(theta)])
    anchor, found = lane_anchor(*lanes_of(arc), state(0.0, 0.0, 0.0, speed), 10, 0.2)
    s = speed * 0.2 * np.arange(1, 11)
    chord = 2 * math.sin((theta[1] - theta[0]) / 2) / (theta[1] - theta[0])  # polyline length / arc length
    phi = -math.pi / 2 + s / (radius * chord)
    expected = np.column_stack([radius * np.cos(phi), radius + radius * np.sin(phi)])
    assert bool(found[0])
    np.testing.assert_allclose(anchor[0, :, :2], expected, atol=0.05)  # the chord's sagitta is 0.017 m
    np.testing.assert_allclose(anchor[0, :, 2], phi + math.pi / 2, atol=(theta[1] - theta[0]) / 2 + 1e-4)


def test_the_lane_is_chosen_by_distance_and_heading_and_none_too_far():
    oncoming = straight(0.2, 30.0, -10.0)  # nearer, but the other way
    ours = straight(-1.5, -10.0, 30.0)
    anchor, found = lane_anchor(*lanes_of(oncoming, ours), state(0.0, 0.0, 0.0, 5.0), 5, 0.2)
    assert bool(found[0]) and torch.allclose(anchor[0, :, 1], torch.tensor(-1.5))
    _, found = lane_anchor(*lanes_of(straight(6.0, -10.0, 30.0)), state(0.0, 0.0, 0.0, 5.0), 5, 0.2)
    assert not bool(found[0])


def test_head_means_around_the_lane_anchor_do_not_turn_with_the_ego():
    torch.manual_seed(0)
    scale = (2.0, 2.0, 0.2)
    head = VariationalMixtureHead(16, 5, num_modes=2, latent=False, anchor="lane", output_scale=scale,
                                  step_s=0.2).eval()
    plain = VariationalMixtureHead(16, 5, num_modes=2, latent=False).eval()
    plain.load_state_dict(head.state_dict())
    lanes = lanes_of(straight(0.0, -10.0, 30.0))
    h = torch.randn(1, 16)
    means = [head(h, x0=state(0.0, 0.3, psi, 6.0), lanes=lanes).mu for psi in (-0.3, 0.0, 0.4)]
    torch.testing.assert_close(means[0], means[1])
    torch.testing.assert_close(means[2], means[1])
    raw = plain(h).mu * torch.tensor(scale)
    t = 0.2 * torch.arange(1, 6)
    torch.testing.assert_close(means[1][..., 0], 6.0 * t + raw[..., 0])  # the lane runs along +x: no rotation
    torch.testing.assert_close(means[1][..., 1], raw[..., 1])
    # with no lane in reach, the constant-velocity anchor along the heading
    far = lanes_of(straight(9.0, -10.0, 30.0))
    cv = VariationalMixtureHead(16, 5, num_modes=2, latent=False, anchor="constant_velocity", output_scale=scale,
                                step_s=0.2).eval()
    cv.load_state_dict(head.state_dict())
    x0 = state(0.0, 0.3, 0.4, 6.0)
    torch.testing.assert_close(head(h, x0=x0, lanes=far).mu, cv(h, x0=x0).mu)

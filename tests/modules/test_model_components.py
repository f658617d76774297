"""Scene encoder, causal network, mixture head and losses on small random tensors."""

from __future__ import annotations

import math

import pytest
import torch
from torch import distributions as D

from core.geometry import wrap_angle
from modules.causal_network import CausalNetwork, SceneEmbeddingCache, mean_over_frames
from modules.losses import (
    PhysVarMixLoss,
    categorical_kl_uniform,
    mixture_nll,
    position_loss,
    uncertainty_loss,
    yaw_loss,
)
from modules.mixture_head import MixtureOutput, VariationalMixtureHead
from modules.physvarmix import PhysVarMixOutput
from modules.scene_encoder import PolylineEncoder, SceneEncoder, TransformerSpec

SMALL = TransformerSpec(d_model=32, num_heads=4, dim_feedforward=64, dropout=0.0)


def generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# --- scene encoder -----------------------------------------------------------------------------------------
def test_polyline_encoder_ignores_padded_points_and_empty_polylines() -> None:
    torch.manual_seed(0)
    encoder = PolylineEncoder(5, SMALL, num_layers=2).eval()
    points = torch.randn(2, 4, 7, 5, generator=generator())
    point_mask = torch.rand(2, 4, 7, generator=generator(1)) < 0.6
    point_mask[:, 0, 0] = True
    point_mask[1, 3] = False  # a polyline without a valid point
    mask = torch.tensor([[True, True, False, True], [True, True, True, True]])  # and one masked polyline
    tokens, valid = encoder(points, mask, point_mask)
    assert valid.tolist() == [[True, True, False, True], [True, True, True, False]]
    assert torch.isfinite(tokens).all() and (tokens[~valid] == 0).all()
    changed = points.masked_fill(~(point_mask & mask[..., None])[..., None], 1e3)
    assert torch.equal(encoder(changed, mask, point_mask)[0], tokens)
    assert not torch.equal(encoder(points + 1.0, mask, point_mask)[0], tokens)  # valid points matter


def scene(n: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = generator(seed)
    return {
        "ego": torch.randn(n, 5, generator=g),
        "agents": torch.randn(n, 6, 4, 7, generator=g),
        "agents_mask": torch.rand(n, 6, generator=g) < 0.6,
        "lanes": torch.randn(n, 5, 8, 10, generator=g),
        "lanes_mask": torch.rand(n, 5, generator=g) < 0.6,
        "lanes_point_mask": torch.rand(n, 5, 8, generator=g) < 0.7,
        "crosswalks": torch.randn(n, 3, 6, 5, generator=g),
        "crosswalks_mask": torch.rand(n, 3, generator=g) < 0.6,
        "crosswalks_point_mask": torch.rand(n, 3, 6, generator=g) < 0.7,
    }


def small_scene_encoder(**kwargs: float) -> SceneEncoder:
    torch.manual_seed(0)
    return SceneEncoder(SMALL, 5, 4 * 7, 10, 5, local_layers=1, global_layers=2, **kwargs)


def test_scene_encoder_ignores_masked_entities() -> None:
    encoder = small_scene_encoder().eval()
    inputs = scene()
    out = encoder(**inputs)
    noisy = dict(inputs)
    for key, mask in (("agents", "agents_mask"), ("lanes", "lanes_mask"), ("crosswalks", "crosswalks_mask")):
        shape = inputs[mask].shape + (1,) * (inputs[key].dim() - inputs[mask].dim())
        noisy[key] = inputs[key].masked_fill(~inputs[mask].view(shape), 1e3)
    assert torch.allclose(encoder(**noisy), out, atol=1e-5)
    bumped = dict(inputs, agents=inputs["agents"] + 1.0)
    assert not torch.allclose(encoder(**bumped), out, atol=1e-3)


def test_scene_encoder_with_nothing_valid_is_finite() -> None:
    encoder = small_scene_encoder()
    inputs = scene()
    for key in ("agents_mask", "lanes_mask", "lanes_point_mask", "crosswalks_mask", "crosswalks_point_mask"):
        inputs[key] = torch.zeros_like(inputs[key])
    out = encoder(**inputs)
    assert torch.isfinite(out).all()
    out.sum().backward()


def test_ego_dropout_zeroes_the_ego_input_only_in_training() -> None:
    encoder = small_scene_encoder(ego_dropout=1.0)
    inputs = scene()
    changed = dict(inputs, ego=inputs["ego"] + 5.0)
    encoder.eval()
    assert not torch.allclose(encoder(**changed), encoder(**inputs))
    encoder.train()
    assert torch.allclose(encoder(**changed), encoder(**inputs))  # dropped at p = 1
    encoder.ego_dropout = 0.5
    inputs = scene(n=16)
    changed = dict(inputs, ego=inputs["ego"] + 5.0)
    kept = encoder(**changed, generator=generator(3)) != encoder(**inputs, generator=generator(3))
    assert kept.any(dim=1).any() and not kept.any(dim=1).all()  # some frames keep it, some drop it


# --- causal network ----------------------------------------------------------------------------------------
def causal_network() -> CausalNetwork:
    torch.manual_seed(0)
    return CausalNetwork(SMALL, num_layers=2, causal_len=8).eval()


@pytest.mark.parametrize("frame", [0, 3, 7])
def test_causal_network_changing_a_frame_changes_no_earlier_output(frame: int) -> None:
    network = causal_network()
    embeddings = torch.randn(2, 8, 32, generator=generator())
    frame_mask = torch.ones(2, 8, dtype=torch.bool)
    out = network(embeddings, frame_mask)
    changed = embeddings.clone()
    changed[:, frame] += 3.0
    new = network(changed, frame_mask)
    assert torch.equal(new[:, :frame], out[:, :frame])
    assert not torch.allclose(new[:, frame:], out[:, frame:])


def test_causal_network_ignores_padded_frames() -> None:
    network = causal_network()
    embeddings = torch.randn(2, 8, 32, generator=generator())
    frame_mask = torch.arange(8)[None].expand(2, 8) >= torch.tensor([[3], [7]])
    out = network(embeddings, frame_mask)
    changed = embeddings.masked_fill(~frame_mask[..., None], 1e3)
    assert torch.isfinite(out).all()
    assert torch.allclose(network(changed, frame_mask)[frame_mask], out[frame_mask], atol=1e-5)


def test_mean_over_valid_frames() -> None:
    hidden = torch.arange(12.0).view(1, 4, 3)
    frame_mask = torch.tensor([[False, True, True, True]])
    assert torch.equal(mean_over_frames(hidden, frame_mask), hidden[0, 1:].mean(0, keepdim=True))


def test_cache_window_takes_every_interval_th_frame() -> None:
    cache = SceneEmbeddingCache(batch_size=1, d_model=1, causal_len=3, interval=2, like=torch.zeros(()))
    for value in range(1, 5):
        cache.push(torch.tensor([[float(value)]]))
    embeddings, valid = cache.window()
    assert embeddings.flatten().tolist() == [0.0, 2.0, 4.0] and valid.flatten().tolist() == [
        False,
        True,
        True,
    ]


# --- mixture head ------------------------------------------------------------------------------------------
def test_head_shapes_clamp_and_latent_sampling() -> None:
    torch.manual_seed(0)
    head = VariationalMixtureHead(32, future_steps=15, num_modes=6, latent_dim=16)
    with torch.no_grad():
        head.log_var.bias.fill_(50.0)
    h = torch.randn(4, 32, generator=generator())
    out = head(h, generator(1))
    assert out.mu.shape == out.log_var.shape == (4, 6, 15, 3) and out.pi.shape == (4, 6)
    assert torch.allclose(out.pi.sum(-1), torch.ones(4)) and (out.log_var == 10.0).all()
    assert torch.equal(head(h, generator(1)).mu, out.mu)  # seeded sample
    assert not torch.equal(head(h, generator(2)).mu, out.mu)  # v is sampled in training
    head.eval()
    assert torch.equal(head(h, generator(1)).mu, head(h, generator(2)).mu)  # the mean at inference
    plain = VariationalMixtureHead(32, future_steps=15, latent=False)
    assert plain.latent is None and plain(h).mu.shape == (4, 6, 15, 3)


def test_head_state_input_embeds_x0_into_the_context() -> None:
    """With state_input the means depend on x0 even without an anchor (and x0's embedding gets gradients);
    without it, x0 only enters through the anchor."""
    h = torch.randn(4, 32, generator=generator())
    x0 = torch.zeros(4, 9)
    turned = x0.clone()
    turned[:, 2], turned[:, 3] = 0.5, 8.0  # another heading and speed
    for state_input in (False, True):
        torch.manual_seed(0)
        head = VariationalMixtureHead(32, future_steps=15, latent=False, state_input=state_input).eval()
        changed = not torch.equal(head(h, x0=x0).mu, head(h, x0=turned).mu)
        assert changed == state_input
    head.train()
    head(h, x0=turned).mu.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.state.parameters())
    with pytest.raises(ValueError, match="state_input needs the current state x0"):
        head(h)


# --- losses ------------------------------------------------------------------------------------------------
def test_kl_is_zero_for_uniform_and_matches_definition() -> None:
    rows = torch.ones(3, dtype=torch.bool)
    assert categorical_kl_uniform(torch.full((3, 6), 1 / 6), rows).abs() < 1e-7
    pi = torch.softmax(torch.randn(3, 6, generator=generator()), -1)
    expected = (
        sum(D.kl_divergence(D.Categorical(pi[b]), D.Categorical(torch.full((6,), 1 / 6))) for b in range(3))
        / 3
    )
    assert torch.allclose(categorical_kl_uniform(pi, rows), expected)


def test_position_and_yaw_losses_match_the_appendix_with_masks() -> None:
    g = generator()
    trajectories = torch.randn(2, 3, 4, 3, generator=g)
    target = torch.randn(2, 4, 3, generator=g)
    mask = torch.tensor([[True, True, False, True], [False, True, True, True]])
    pos_sum, yaw_sum, count = 0.0, 0.0, 0
    for b in range(2):
        for s in range(3):
            for t in range(4):
                if mask[b, t]:
                    pos_sum += (trajectories[b, s, t, :2] - target[b, t, :2]).abs().sum().item()
                    yaw = (trajectories[b, s, t, 2] - target[b, t, 2]).item()
                    yaw_sum += abs(math.remainder(yaw, 2 * math.pi))
                    count += 1
    assert position_loss(trajectories, target, mask).item() == pytest.approx(pos_sum / count, rel=1e-5)
    assert yaw_loss(trajectories, target, mask).item() == pytest.approx(yaw_sum / count, rel=1e-5)
    masked_changed = target.masked_fill(~mask[..., None], 1e3)
    assert position_loss(trajectories, masked_changed, mask) == position_loss(trajectories, target, mask)


def test_uncertainty_loss_and_wrap() -> None:
    log_var = torch.randn(2, 6, 15, 3, generator=generator())
    rows = torch.tensor([True, False])
    expected = -torch.log(log_var[0].exp() + 1e-6).mean()
    assert torch.allclose(uncertainty_loss(log_var, rows), expected)
    assert torch.allclose(
        wrap_angle(torch.tensor([3 * math.pi / 2, -3 * math.pi / 2])),
        torch.tensor([-math.pi / 2, math.pi / 2]),
    )


def test_mixture_nll_matches_torch_distributions() -> None:
    g = generator()
    mu = torch.randn(3, 6, 5, 3, generator=g)
    log_var = torch.randn(3, 6, 5, 3, generator=g)
    pi = torch.softmax(torch.randn(3, 6, generator=g), -1)
    target = mu[:, 0] + 0.3 * torch.randn(3, 5, 3, generator=g)
    mask = torch.ones(3, 5, dtype=torch.bool)
    components = D.Independent(D.Normal(mu.flatten(2), (0.5 * log_var).exp().flatten(2)), 1)
    density = D.MixtureSameFamily(D.Categorical(pi), components)
    expected = (-density.log_prob(target.flatten(1)) / 5).mean()
    assert torch.allclose(mixture_nll(mu, log_var, pi, target, mask), expected, atol=1e-5)
    mask[1] = False  # a row with no valid step drops out
    expected = (-density.log_prob(target.flatten(1)) / 5)[[0, 2]].mean()
    assert torch.allclose(mixture_nll(mu, log_var, pi, target, mask), expected, atol=1e-5)


def test_loss_switches_of_the_ring_road_study() -> None:
    """top_mean: L_pos / L_yaw on references[:, :1] only (the smoothed states get no gradient from them);
    aux_mean_detached: L_aux's value unchanged, no gradient into the means."""
    g = generator()
    mu = torch.randn(2, 6, 4, 3, generator=g, requires_grad=True)
    mixture = MixtureOutput(mu, torch.randn(2, 6, 4, 3, generator=g), torch.softmax(torch.randn(2, 6, generator=g), -1))
    references = torch.randn(2, 3, 4, 3, generator=g, requires_grad=True)
    states = torch.randn(2, 3, 4, 9, generator=g, requires_grad=True)
    output = PhysVarMixOutput(mixture, references, torch.ones(2, 3), states, torch.ones(2, dtype=torch.bool))
    target, mask = torch.randn(2, 4, 3, generator=g), torch.ones(2, 4, dtype=torch.bool)
    paper = PhysVarMixLoss()(output, target, mask)
    assert paper["pos"] == position_loss(states[..., :3], target, mask)
    top = PhysVarMixLoss(trajectory_loss_on="top_mean", aux_mean_detached=True)(output, target, mask)
    assert top["pos"] == position_loss(references[:, :1], target, mask)
    assert top["yaw"] == yaw_loss(references[:, :1], target, mask)
    assert top["aux"] == paper["aux"]
    top["loss"].backward()
    assert states.grad is None and mu.grad is None
    assert references.grad[:, 1:].abs().sum() == 0 and references.grad[:, 0].abs().sum() > 0
    with pytest.raises(ValueError, match="trajectory_loss_on must be one of"):
        PhysVarMixLoss(trajectory_loss_on="mean")

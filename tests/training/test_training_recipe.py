"""The training recipe's parts against independent transcriptions: the anchored, scaled mixture head, the
mean-first NMS candidate, the warm-up + cosine learning-rate factor, the log split filter, and a last.ckpt
that is the last."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from train_helpers import train_config

from modules.lightning_module import lr_factor
from modules.mixture_head import VariationalMixtureHead, anchor_trajectory
from modules.physics import nms_sampling
from pipelines.preprocess.shard_reader import in_logs
from pipelines.training import train


def test_constant_velocity_anchor_is_the_straight_line_at_the_current_speed():
    x0 = torch.tensor([[1.0, -2.0, 0.3, 5.0, 0.7, 0.1, 0.5, 0.2, 0.0]])
    anchor = anchor_trajectory(x0, 15, 0.2, "constant_velocity")[0].numpy()
    t = 0.2 * np.arange(1, 16)
    expected = np.column_stack([1.0 + np.cos(0.3) * 5.0 * t, -2.0 + np.sin(0.3) * 5.0 * t, np.full(15, 0.3)])
    np.testing.assert_allclose(anchor, expected, atol=1e-5)
    still = anchor_trajectory(x0, 15, 0.2, "pose")[0].numpy()
    np.testing.assert_allclose(still, np.tile([1.0, -2.0, 0.3], (15, 1)), atol=1e-6)


def test_anchored_head_means_are_the_anchor_plus_scaled_offsets_along_the_heading():
    torch.manual_seed(0)
    scale = (2.0, 3.0, 0.5)
    plain = VariationalMixtureHead(16, 5, num_modes=2, latent=False).eval()
    anchored = VariationalMixtureHead(16, 5, num_modes=2, latent=False, anchor="constant_velocity",
                                      anchor_at="origin", output_scale=scale, step_s=0.2).eval()
    anchored.load_state_dict(plain.state_dict())
    h = torch.randn(3, 16)
    x0 = torch.zeros(3, 9)
    x0[:, 0], x0[:, 1] = 5.0, -3.0  # the ego away from the origin (a perturbed frame): the anchor starts at the origin
    x0[:, 2], x0[:, 3] = torch.tensor([0.0, 1.0, -2.0]), torch.tensor([0.0, 4.0, 8.0])
    raw, out = plain(h), anchored(h, x0=x0)
    psi = x0[:, 2, None, None]
    along, across = scale[0] * raw.mu[..., 0], scale[1] * raw.mu[..., 1]
    distance = x0[:, 3, None, None] * 0.2 * torch.arange(1, 6)
    expected_x = torch.cos(psi) * (distance + along) - torch.sin(psi) * across
    expected_y = torch.sin(psi) * (distance + along) + torch.cos(psi) * across
    torch.testing.assert_close(out.mu[..., 0], expected_x)
    torch.testing.assert_close(out.mu[..., 1], expected_y)
    torch.testing.assert_close(out.mu[..., 2], psi + scale[2] * raw.mu[..., 2])
    # sigma scales with the output: log sigma^2 shifted by 2 log(scale)
    torch.testing.assert_close(out.sigma, raw.sigma * torch.tensor(scale))
    at_ego = VariationalMixtureHead(16, 5, num_modes=2, latent=False, anchor="constant_velocity",
                                    output_scale=scale, step_s=0.2).eval()
    at_ego.load_state_dict(plain.state_dict())
    torch.testing.assert_close(at_ego(h, x0=x0).mu[..., :2], out.mu[..., :2] + x0[:, None, None, :2])
    with pytest.raises(ValueError, match="needs the current state"):
        anchored(h)
    with pytest.raises(ValueError, match="anchor"):
        VariationalMixtureHead(16, 5, anchor="goal")
    with pytest.raises(ValueError, match="output_scale"):
        VariationalMixtureHead(16, 5, output_scale=(1.0, 1.0))


def test_a_frame_heading_anchor_runs_along_the_x_axis_and_ignores_the_ego_heading():
    """anchor_heading=frame: the anchor is the straight line along the frame's x-axis at the ego's speed, the
    offsets are in the frame's axes, and the means are the same whatever the ego's heading."""
    torch.manual_seed(2)
    scale = (2.0, 3.0, 0.5)
    plain = VariationalMixtureHead(16, 5, num_modes=2, latent=False).eval()
    framed = VariationalMixtureHead(16, 5, num_modes=2, latent=False, anchor="constant_velocity",
                                    anchor_heading="frame", output_scale=scale, step_s=0.2).eval()
    framed.load_state_dict(plain.state_dict())
    h = torch.randn(3, 16)
    x0 = torch.zeros(3, 9)
    x0[:, 0], x0[:, 1], x0[:, 3] = 1.5, -0.5, torch.tensor([0.0, 4.0, 8.0])
    turned = x0.clone()
    turned[:, 2] = torch.tensor([0.4, -1.0, 2.5])
    raw, out = plain(h), framed(h, x0=turned)
    distance = x0[:, 3, None, None] * 0.2 * torch.arange(1, 6)
    torch.testing.assert_close(out.mu[..., 0], 1.5 + distance + scale[0] * raw.mu[..., 0])
    torch.testing.assert_close(out.mu[..., 1], -0.5 + scale[1] * raw.mu[..., 1])
    torch.testing.assert_close(out.mu[..., 2], scale[2] * raw.mu[..., 2])
    torch.testing.assert_close(out.mu, framed(h, x0=x0).mu)
    with pytest.raises(ValueError, match="anchor_heading"):
        VariationalMixtureHead(16, 5, anchor_heading="lane")


def test_mean_first_makes_the_most_probable_sample_the_top_modes_mean():
    torch.manual_seed(1)
    mu, sigma = torch.randn(4, 3, 6, 3) * 5, torch.full((4, 3, 6, 3), 2.0)
    pi = torch.softmax(torch.randn(4, 3), dim=1)
    top = pi.argmax(dim=1)
    samples, _ = nms_sampling(mu, sigma, pi, 6, 1.4, 4, torch.Generator().manual_seed(0), mean_first=True)
    torch.testing.assert_close(samples[:, 0], mu[torch.arange(4), top])
    random, _ = nms_sampling(mu, sigma, pi, 6, 1.4, 4, torch.Generator().manual_seed(0))
    assert not torch.allclose(random[:, 0], mu[torch.arange(4), top])


def test_learning_rate_factor_warms_up_linearly_then_decays_by_a_cosine():
    factor = lr_factor("cosine", 10, 110, 0.1)
    assert factor(0) == pytest.approx(0.1) and factor(9) == pytest.approx(1.0)
    for step in (10, 35, 60, 85, 110):
        progress = (step - 10) / 100
        assert factor(step) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress)))
    assert factor(500) == pytest.approx(0.1)
    assert lr_factor("constant", 0, 100, 0.0)(77) == 1.0
    with pytest.raises(ValueError, match="schedule"):
        lr_factor("linear", 0, 100, 0.0)


def test_log_splits_select_scenes_by_their_log_name():
    assert in_logs("2021.07.01.12.23.57_veh-37_00000_00100/scene-0003", ["2021.07.01.12.23.57_veh-37_00000_00100"])
    assert not in_logs("2021.07.01.08.27.54_veh-35_00000_00100/scene-0003", ["2021.07.01.12.23.57_veh-37_00000_00100"])


def test_last_checkpoint_holds_the_final_step_whatever_the_best_checkpoint_does(shards, tmp_path):
    # A best-checkpoint callback that saves at the first validation only (a constant monitor never improves):
    # last.ckpt must still be the run's final weights, not those of the best step.
    run_dir = train(train_config(shards, tmp_path, "trainer.max_steps=4", "trainer.val_check_interval=2",
                                 "logger=csv", "~callbacks.bev", "callbacks.checkpoint.monitor=train/nonfinite_steps"))
    last = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert last["global_step"] == 4

"""Ring-road experiment (issue 7): exact expert data, the sliding history window, the closed-loop metric,
one short fit of every configured method, and the pipeline's outputs on a tiny run."""

from __future__ import annotations

import math
from pathlib import Path

import lightning as L
import pandas as pd
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torch.utils.data import DataLoader

from core.config import compose_config
from core.geometry import to_frame
from datamodules.ring_road import ExpertStream, Perturbation
from modules.ring_road.features import agent_features, ccil_features
from modules.ring_road.ring import circle_polyline, circle_pose, pure_pursuit, recovery_path
from modules.ring_road.unroll import unroll
from pipelines.ring_road.__main__ import link_latest, run
from pipelines.ring_road.evaluation import closed_loop, radius_errors, start_histories

METHODS = ("bc", "bc_perturb", "urban_driver", "ccil", "physvarmix")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def config(*overrides: str):
    return compose_config("ring_road/main", overrides)


def expert_policy(history: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """The perfect policy: 1 m of arc further along the circle from the newest pose."""
    angle = torch.atan2(history[:, -1, 1], history[:, -1, 0])
    return circle_pose(radius, angle + 1.0 / radius)


def test_expert_data_is_exact() -> None:
    stream = ExpertStream(64, 10, 3, (10.0, 100.0), seed=0, perturbation=None)
    batch = stream.sample(torch.Generator().manual_seed(0), torch.Generator().manual_seed(1))
    history, future, radius = (batch[k].double() for k in ("history", "future", "radius"))
    assert history.shape == (64, 10, 3) and future.shape == (64, 3, 3)
    assert radius.min() >= 10 and radius.max() <= 100
    poses = torch.cat([history, future], dim=1)
    angle = torch.atan2(history[:, -1, 1], history[:, -1, 0])
    for offset in range(-9, 4):  # every pose, directly: offset metres of arc from the current one
        expected = angle + offset / radius
        got = poses[:, 9 + offset]
        torch.testing.assert_close(got[:, 0], radius * torch.cos(expected), atol=2e-4, rtol=0)
        torch.testing.assert_close(got[:, 1], radius * torch.sin(expected), atol=2e-4, rtol=0)
        yaw_error = torch.remainder(got[:, 2] - expected - math.pi / 2 + math.pi, 2 * math.pi) - math.pi
        assert yaw_error.abs().max() < 1e-5
    # The target in the agent frame: a chord of 1 m of arc, turning 1/r to the left.
    local = to_frame(future[:, :1], history[:, -1])[:, 0]
    turn = 1 / radius
    expected = torch.stack([radius * torch.sin(turn), radius * (1 - torch.cos(turn)), turn], dim=-1)
    torch.testing.assert_close(local, expected, atol=2e-5, rtol=0)


def test_features_have_the_appendix_sizes_and_the_expert_never_sees_an_offset() -> None:
    history = start_histories(50.0, 8, 10, seed=0)
    radius = torch.full((8,), 50.0)
    features = agent_features(history, radius)
    assert features.shape == (8, 32)
    assert features[:, -2:].abs().max() < 1e-5  # the nearest circle point is the agent itself
    ccil, _ = ccil_features(history, radius, torch.zeros(8, 10, 2))
    assert ccil.shape == (8, 20)
    assert ccil.abs().max() < 1e-4


def test_pure_pursuit_is_the_expert_on_the_circle_and_steers_back_off_it() -> None:
    history = start_histories(50.0, 4, 10, seed=0)
    radius = torch.full((4,), 50.0)
    torch.testing.assert_close(pure_pursuit(history[:, -1], radius, 10.0), expert_policy(history, radius))
    outside = history[:, -1].clone()
    outside[:, :2] *= 52.0 / 50.0
    path = recovery_path(outside, radius, 30, Perturbation().lookahead)
    error = (path[..., :2].norm(dim=-1) - 50.0).abs()
    assert error[:, 0].min() > 1.5 and error[:, -1].max() < 0.5


def test_rollout_drops_the_oldest_pose() -> None:
    seen = []

    def recording(history: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        seen.append(history.clone())
        return history[:, -1] + torch.tensor([1.0, 0.0, 0.0])

    history = torch.arange(2 * 4 * 3, dtype=torch.float32).view(2, 4, 3)
    poses = unroll(recording, history, torch.ones(2), steps=3)
    for before, after, pose in zip(seen, seen[1:], poses.unbind(1), strict=False):
        assert after.shape == before.shape
        torch.testing.assert_close(after, torch.cat([before[:, 1:], pose[:, None]], dim=1))
    torch.testing.assert_close(seen[2][:, 0], history[:, 2])  # the oldest poses left first


def test_the_expert_scores_zero_radius_error_and_a_drifting_policy_does_not() -> None:
    history = start_histories(50.0, 10, 10, seed=3)
    errors = radius_errors(closed_loop(expert_policy, history, 50.0, 100), 50.0, 2.0)
    for name, values in errors.items():
        assert values.abs().max() < 1e-3, name

    def one_metre_out(history: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        return expert_policy(history, radius + 1.0)

    off = radius_errors(closed_loop(one_metre_out, history, 50.0, 100), 50.0, 0.5)
    for name in ("mean_abs_error", "max_abs_error", "final_abs_error"):
        torch.testing.assert_close(off[name], torch.ones(10, dtype=off[name].dtype), atol=1e-3, rtol=0)
    assert (off["pct_beyond_threshold"] == 100.0).all()


LANE_ANCHOR = ("+methods.physvarmix.module.head.anchor=lane", "+methods.physvarmix.module.head.step_s=1.0",
               "+methods.physvarmix.module.head.output_scale=[0.1,0.1,0.05]")


def test_the_circle_as_a_centreline_in_the_agent_frame() -> None:
    """Points 1 m of arc apart on the circle, counter-clockwise, the third at the foot of the pose."""
    radius = torch.tensor([50.0, 20.0])
    pose = torch.stack([circle_pose(radius[0], torch.tensor(0.3)), circle_pose(radius[1], torch.tensor(-2.0))])
    pose[1, :2] *= 1.05  # one metre outside its circle, facing along it
    centre = circle_polyline(pose, radius)
    torch.testing.assert_close(centre[0, 2], torch.zeros(2), atol=1e-5, rtol=0)
    torch.testing.assert_close(centre[1, 2], torch.tensor([0.0, 1.0]), atol=1e-5, rtol=0)  # the circle on its left
    chords = (centre[:, 1:] - centre[:, :-1]).norm(dim=-1)
    expected = 2 * radius[:, None] * torch.sin(0.5 / radius[:, None])
    torch.testing.assert_close(chords, expected.expand_as(chords), atol=1e-5, rtol=0)
    assert (centre[:, 3:, 0] > 0).all()  # ahead of the pose: counter-clockwise is the driving direction


@pytest.mark.parametrize("method, overrides", [*((m, ()) for m in METHODS),
                                               ("physvarmix", ("methods.physvarmix.module.mpc.enabled=false",)),
                                               ("physvarmix", LANE_ANCHOR)])
def test_each_method_trains(method: str, overrides: tuple[str, ...], tmp_path: Path) -> None:
    """A few AdamW steps on one fixed batch from the method's own data config: finite, and the loss drops
    (PhysVarMix also without its MPC, the ring road's "w/o MPC" row of docs/ring-road.md)."""
    cfg = config(f"ring_road/method=[{method}]", "data.batch_size=64", *overrides)
    spec = cfg.methods[method]
    L.seed_everything(0, verbose=False)
    stream = instantiate(OmegaConf.merge(cfg.data, spec.get("data", {}))).stream
    batch = next(iter(stream))
    module = instantiate(spec.module)
    trainer = L.Trainer(
        max_steps=20, accelerator="cpu", log_every_n_steps=1, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False,
        logger=L.pytorch.loggers.CSVLogger(tmp_path, name="", version=""),
    )
    trainer.fit(module, DataLoader([batch] * 20, batch_size=None))
    if overrides and "mpc.enabled=false" in overrides[0]:  # no MPC: the executed trajectories are the references
        output = module.eval()(batch["history"], batch["radius"])
        assert output.states is None and torch.equal(output.trajectories, output.references)
    losses = torch.tensor(pd.read_csv(tmp_path / "metrics.csv")["train/loss"].dropna().to_numpy())
    assert len(losses) == 20 and torch.isfinite(losses).all()
    assert losses[-5:].mean() < losses[:5].mean()


def test_pipeline_writes_every_output(tmp_path: Path) -> None:
    cfg = config("trainer.max_steps=2", "data.batch_size=16", "evaluation.repetitions=3",
                 "evaluation.steps=4")
    run_dir = tmp_path / "ring_road" / "2000-01-01_00-00-00"
    results = run(cfg, run_dir)
    link_latest(run_dir)
    assert set(results) == set(METHODS)
    assert (tmp_path / "ring_road" / "latest").resolve() == run_dir.resolve()
    for name in ("config.yaml", "report.md", "results.json", "ring_road.png", "ring_road_bc.png"):
        assert (run_dir / name).stat().st_size > 0, name
    rollouts = pd.read_parquet(run_dir / "rollouts.parquet")
    assert list(rollouts.columns) == ["method", "repetition", "step", "x", "y", "yaw"]
    assert len(rollouts) == len(METHODS) * 3 * 5
    assert "${" not in (run_dir / "config.yaml").read_text()

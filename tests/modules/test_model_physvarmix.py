"""The composed model, its config and its LightningModule on random tensors of the documented shapes."""

from __future__ import annotations

import math

import lightning as L
import pytest
import torch
from hydra.utils import instantiate
from torch.utils.data import DataLoader

from core.config import CONF_DIR
from core.contract import InputSpec
from modules.batch import SCENE_KEYS, random_batch, select_targets
from modules.lightning_module import PhysVarMixModule
from modules.physics import sector_constraint
from modules.physvarmix import PhysVarMixOutput
from modules.summary import compose_model_config
from modules.summary import main as summary_main

# Small widths, one layer per transformer, few entities: everything but the size test runs on this.
TINY = [
    "transformer.d_model=32",
    "transformer.num_heads=4",
    "transformer.dim_feedforward=64",
    "transformer.dropout=0.0",
    "encoder.local_layers=1",
    "encoder.global_layers=1",
    "causal.num_layers=1",
    "inputs.causal_len=4",
    "inputs.num_agents=5",
    "inputs.agent_history=3",
    "inputs.num_lanes=4",
    "inputs.lane_points=6",
    "inputs.num_crosswalks=3",
    "inputs.crosswalk_points=5",
]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def build(*overrides: str, seed: int = 0) -> tuple[PhysVarMixModule, InputSpec]:
    config = compose_model_config([*TINY, *overrides])
    torch.manual_seed(seed)
    module = instantiate(config)
    return module, module.model.inputs


def batch_for(
    spec: InputSpec, size: int = 3, seed: int = 0, per_position: bool = False
) -> dict[str, torch.Tensor]:
    return random_batch(spec, size, torch.Generator().manual_seed(seed), per_position=per_position)


def loss_of(
    module: PhysVarMixModule, batch: dict, generator: torch.Generator | None = None
) -> dict[str, torch.Tensor]:
    output = module.model(batch, generator)
    target, target_mask, _ = select_targets(batch, module.model.per_position)
    return module.criterion(output, target, target_mask)


def test_parameter_count_matches_table_1(capsys: pytest.CaptureFixture[str]) -> None:
    summary_main([])
    total = int(capsys.readouterr().out.strip().splitlines()[-1].removeprefix("total_params="))
    assert 2_250_000 <= total <= 2_750_000  # 2.5M +/- 10%


def test_output_shapes_train_and_eval() -> None:
    module, spec = build()
    batch = batch_for(spec)
    output = module.model(batch)
    assert output.trajectories.shape == (3, 6, 15, 3) and output.states.shape == (3, 6, 15, 9)
    assert output.probs.shape == (3, 6) and output.row_mask.all()
    module.eval()
    with torch.no_grad():
        output = module.model(batch)
    assert output.trajectories.shape == (3, 6, 15, 3) and torch.isfinite(output.states).all()


def test_context_is_the_mean_in_training_and_the_newest_state_at_inference() -> None:
    model = build()[0].model  # dropout 0: train and eval run the same arithmetic
    embeddings = torch.randn(2, 4, 32, generator=torch.Generator().manual_seed(0))
    frame_mask = torch.tensor([[False, True, True, True], [True] * 4])
    hidden = model.causal_network(embeddings, frame_mask)
    h, rows = model.context(embeddings, frame_mask)
    assert torch.allclose(h[0], hidden[0, 1:].mean(0), atol=1e-6) and torch.allclose(h[1], hidden[1].mean(0))
    model.eval()
    h, rows = model.context(embeddings, frame_mask)
    assert torch.allclose(h, hidden[:, -1], atol=1e-5) and rows.all()


def frame_of(batch: dict[str, torch.Tensor], t: int) -> dict[str, torch.Tensor]:
    """What a simulator step hands the model: frame t of the window (L = 1) and the current state."""
    return {**{key: batch[key][:, t : t + 1] for key in SCENE_KEYS}, "ego_state0": batch["ego_state0"]}


def incremental_and_full(
    interval: int, padded: int, dtype: torch.dtype
) -> tuple[PhysVarMixOutput, PhysVarMixOutput]:
    """The newest frame's output of a full-window pass and of frame-by-frame ``step`` calls (with the simulator's
    frames between window frames), the model and inputs in ``dtype``."""
    module, spec = build(f"inputs.causal_interval={interval}")
    model = module.model.eval().to(dtype)

    def cast(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {key: value.to(dtype) if value.is_floating_point() else value for key, value in batch.items()}

    batch = batch_for(spec, size=2)
    batch["frame_mask"][:] = True
    batch["frame_mask"][:, :padded] = False  # the scene starts inside the window
    batch = cast(batch)
    between = cast(batch_for(spec, size=2, seed=1))  # frames the simulator steps through between window frames
    with torch.no_grad():
        full = model(batch, torch.Generator().manual_seed(5))
        cache = model.new_cache(2, batch["ego"])
        for t in range(padded, spec.causal_len):
            for _ in range(interval - 1 if t > padded else 0):
                model.step(frame_of(between, t), cache)
            incremental = model.step(frame_of(batch, t), cache, torch.Generator().manual_seed(5))
    return incremental, full


@pytest.mark.parametrize("interval", [1, 2])
@pytest.mark.parametrize("padded", [0, 2])
def test_incremental_inference_equals_full_recompute(interval: int, padded: int) -> None:
    """Everything before the MPC agrees to float32 precision (measured: mixture means 7e-7, references 1e-6),
    and in float64 the whole pass, smoothed trajectories included, agrees to rounding (measured 2e-15).

    The float32 smoothed trajectories are not compared: the float32 Gauss-Newton solve is accurate to about 1e-3 m
    against the float64 solve of the same reference (its roundoff, not its conditioning: in float64 a 1e-6 change of
    the reference moves the solution by 3e-7), so a 1e-6 difference before it becomes up to 1.3e-3 m after it,
    depending on the BLAS kernels and thread count (issue 27)."""
    incremental, full = incremental_and_full(interval, padded, torch.float32)
    assert torch.allclose(incremental.mixture.mu, full.mixture.mu, atol=1e-5)
    assert torch.allclose(incremental.mixture.sigma, full.mixture.sigma, atol=1e-5)
    assert torch.allclose(incremental.mixture.pi, full.mixture.pi, atol=1e-6)
    assert torch.allclose(incremental.probs, full.probs, atol=1e-6)  # NMS kept the same candidates ...
    assert torch.allclose(incremental.references, full.references, atol=1e-5)  # ... and after the sector
    incremental, full = incremental_and_full(interval, padded, torch.float64)
    assert full.trajectories.dtype == torch.float64
    for name in ("references", "trajectories", "states"):
        assert torch.allclose(getattr(incremental, name), getattr(full, name), rtol=0, atol=1e-9), name


def test_eval_aggregation_mean_reads_the_training_context_at_inference() -> None:
    """causal.eval_aggregation=mean: in eval mode the head gets the mean of the valid frames' hidden states,
    computed here independently from the causal network's outputs; newest (default) gets the last one."""
    module, spec = build("causal.eval_aggregation=mean")
    model = module.model.eval()
    batch = batch_for(spec, size=2)
    batch["frame_mask"][:] = True
    batch["frame_mask"][0, :2] = False
    with torch.no_grad():
        embeddings = model.encode(batch, batch["frame_mask"])
        hidden = model.causal_network(embeddings, batch["frame_mask"])
        h, _ = model.context(embeddings, batch["frame_mask"])
        valid = batch["frame_mask"][..., None].float()
        assert torch.allclose(h, (hidden * valid).sum(1) / valid.sum(1), atol=1e-6)
        model.eval_aggregation = "newest"
        assert torch.equal(model.context(embeddings, batch["frame_mask"])[0], hidden[:, -1])
    with pytest.raises(Exception, match="causal.eval_aggregation must be newest or mean, got 'last'"):
        build("causal.eval_aggregation=last")  # Hydra wraps it; train.py's build() unwraps the InputError


def test_loss_decreases_when_training() -> None:
    module, spec = build("optim.lr=1e-3", "optim.warmup_steps=0")  # no warm-up: the full rate from step 0
    batch = batch_for(spec, size=4)
    optimizer = module.configure_optimizers()["optimizer"]
    losses = []
    for step in range(8):
        terms = loss_of(module, batch, torch.Generator().manual_seed(step))
        optimizer.zero_grad()
        terms["loss"].backward()
        optimizer.step()
        losses.append(terms["loss"].item())
    assert all(torch.isfinite(torch.tensor(losses)))
    assert sum(losses[-3:]) / 3 < 0.9 * sum(losses[:3]) / 3


def test_gradients_reach_every_parameter_through_the_batched_mpc() -> None:
    module, spec = build("encoder.ego_dropout=0.0")
    terms = loss_of(module, batch_for(spec))
    terms["loss"].backward()
    missing = [name for name, p in module.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing
    # the position loss alone reaches the mode means through NMS sampling and the MPC's implicit gradient
    module.zero_grad()
    terms = loss_of(module, batch_for(spec))
    terms["pos"].backward()
    assert module.model.head.mu.weight.grad.abs().sum() > 0
    assert module.model.scene_encoder.lane.embed[0].weight.grad.abs().sum() > 0


def test_deterministic_under_a_seed() -> None:
    first, spec = build(seed=1)
    second, _ = build(seed=1)
    batch = batch_for(spec)
    a = loss_of(first, batch, torch.Generator().manual_seed(3))
    b = loss_of(second, batch, torch.Generator().manual_seed(3))
    assert all(torch.equal(a[name], b[name]) for name in a)


def test_per_position_training_predicts_every_frame() -> None:
    module, spec = build("causal.train_aggregation=per_position")
    batch = batch_for(spec, per_position=True)
    output = module.model(batch)
    assert output.trajectories.shape[0] == 3 * spec.causal_len
    assert torch.equal(output.row_mask, batch["frame_mask"].flatten())
    loss_of(module, batch)["loss"].backward()
    module.eval()
    with torch.no_grad():
        assert module.model(batch).trajectories.shape[0] == 3  # inference: the newest frame


ABLATIONS = sorted(p.stem for p in (CONF_DIR / "experiment" / "ablation").glob("*.yaml"))


@pytest.mark.parametrize(
    "overrides",
    [*([f"experiment=ablation/{name}"] for name in ABLATIONS), ["sector.mode=per_step"], ["head.latent=false"]],
    ids=lambda o: ",".join(o),
)
def test_table_2_switches_run(overrides: list[str]) -> None:
    """Every Table 2 row (and the two switches outside it) trains: finite terms, a gradient for the head. What
    each row changes is asserted by the tests below and in tests/conf/test_configs.py."""
    module, spec = build(*overrides)
    batch = batch_for(spec, size=2)
    terms = loss_of(module, batch)
    assert set(terms) == {"pos", "yaw", "unc", "kl", "aux", "loss"}
    assert all(torch.isfinite(value) for value in terms.values())
    terms["loss"].backward()
    assert module.model.head.mu.weight.grad.abs().sum() > 0


def eval_pair(row: str, batch: dict, seed: int = 1) -> tuple[PhysVarMixOutput, PhysVarMixOutput, PhysVarMixModule]:
    """The paper's model and the Table 2 row's, built from the same seed, on one batch with the same generator:
    (paper's output, row's output, row's module)."""
    outputs, modules = [], []
    for overrides in ((), (f"experiment=ablation/{row}",)):
        module = build(*overrides)[0].eval()
        with torch.no_grad():
            outputs.append(module.model(batch, torch.Generator().manual_seed(seed)))
        modules.append(module)
    return outputs[0], outputs[1], modules[1]


def polar_in_ego_frame(points: torch.Tensor, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(radius, bearing) of points [N, S, T, >=2] seen from each row's current pose x0 [N, 9], in float64."""
    offset = (points[..., :2] - x0[:, None, None, :2]).double()
    heading = x0[:, None, None, 2].double()
    dx = offset[..., 0] * torch.cos(heading) + offset[..., 1] * torch.sin(heading)
    dy = -offset[..., 0] * torch.sin(heading) + offset[..., 1] * torch.cos(heading)
    return torch.hypot(dx, dy), torch.atan2(dy, dx)


def test_wo_mpc_executes_the_references_unsmoothed() -> None:
    """w/o MPC: no smoothed states, the trajectories are the references, which are the paper model's own (the
    MPC runs after them); the paper's model smooths them."""
    spec = build()[1]
    batch = batch_for(spec, size=3)
    paper, row, module = eval_pair("wo_mpc", batch)
    assert module.model.mpc_enabled is False and row.states is None
    assert torch.equal(row.trajectories, row.references) and torch.equal(row.references, paper.references)
    assert paper.states is not None and (paper.trajectories - paper.references).abs().max() > 1e-3


def test_wo_sector_leaves_the_references_outside_the_sector() -> None:
    """w/o Sector: the references are the raw samples, many beyond r_max = 50 m or 45 deg off the ego's heading
    (30 m/s for 3 s); the paper's model projects exactly those onto the sector's boundary (sector_constraint
    on the same references) and leaves the ones inside as they are."""
    spec = build()[1]
    batch = batch_for(spec, size=4)
    batch["ego_state0"][:, 3] = 30.0
    paper, row, module = eval_pair("wo_sector", batch)
    x0 = batch["ego_state0"]
    assert module.model.sector.enabled is False
    radius, bearing = polar_in_ego_frame(row.references, x0)
    outside = (radius > 50.0) | (bearing.abs() > math.pi / 4)
    assert (radius > 50.5).float().mean() > 0.1 and (bearing.abs() > math.pi / 4 + 0.05).float().mean() > 0.1
    rows, samples = row.references.shape[:2]
    origin, heading = x0[:, None, :2].expand(rows, samples, 2), x0[:, None, 2].expand(rows, samples)
    expected = sector_constraint(row.references[..., :2], origin, heading, 50.0, math.pi / 4)
    assert torch.allclose(paper.references[..., :2], expected, atol=1e-4)
    assert torch.equal(paper.references[..., 2], row.references[..., 2])  # the yaw is not touched
    radius, bearing = polar_in_ego_frame(paper.references, x0)
    assert (radius <= 50.0 + 1e-3).all() and (bearing.abs() <= math.pi / 4 + 1e-5).all()
    assert torch.equal(paper.references[~outside], row.references[~outside])


def test_wo_nms_references_are_the_mode_means_sorted_by_weight() -> None:
    """w/o NMS: the K mode means in descending weight, with their weights (then the sector, which is on); the
    paper's NMS draws samples around them (only its first is the top mode's mean: mean_first)."""
    spec = build()[1]
    batch = batch_for(spec, size=3)
    paper, row, module = eval_pair("wo_nms", batch)
    assert module.model.sampler.enabled is False
    mu, pi, x0 = row.mixture.mu, row.mixture.pi, batch["ego_state0"]
    order = [sorted(range(pi.shape[1]), key=lambda k: -float(pi[n, k])) for n in range(pi.shape[0])]
    means = torch.stack([mu[n, order[n]] for n in range(len(order))])
    assert torch.equal(row.probs, torch.stack([pi[n, order[n]] for n in range(len(order))]))
    rows, samples = means.shape[:2]
    expected = sector_constraint(means[..., :2], x0[:, None, :2].expand(rows, samples, 2),
                                 x0[:, None, 2].expand(rows, samples), 50.0, math.pi / 4)
    assert torch.allclose(row.references[..., :2], expected, atol=1e-5)
    assert torch.equal(row.references[..., 2], means[..., 2])
    assert torch.equal(paper.mixture.mu, row.mixture.mu)  # the same head: only the sampling differs
    assert (paper.references[:, 1:] - row.references[:, 1:]).abs().amax(dim=(-1, -2)).min() > 1e-3


def test_wo_causal_reads_only_the_newest_frame() -> None:
    """w/o Causal (the row's config, not the bare switch): changing every older frame leaves the output as it is,
    changing the newest changes it; the paper's model reads the older frames."""
    spec = build()[1]
    batch = batch_for(spec, size=2)
    batch["frame_mask"][:] = True
    older, newest = dict(batch), dict(batch)
    for key in ("ego", "agents", "lanes", "crosswalks"):
        older[key], newest[key] = batch[key].clone(), batch[key].clone()
        older[key][:, :-1] += 3.0
        newest[key][:, -1] += 3.0
    results = {}
    for name, overrides in (("paper", ()), ("row", ("experiment=ablation/wo_causal",))):
        model = build(*overrides)[0].model.eval()
        with torch.no_grad():
            results[name] = [model(b, torch.Generator().manual_seed(0)) for b in (batch, older, newest)]
        if name == "row":
            assert model.causal_network is None
    same, older_out, newest_out = results["row"]
    for field in ("references", "states"):
        assert torch.equal(getattr(same, field), getattr(older_out, field)), field
    assert (same.mixture.mu - newest_out.mixture.mu).abs().max() > 1e-3
    same, older_out, _ = results["paper"]
    assert (same.mixture.mu - older_out.mixture.mu).abs().max() > 1e-3


def ego_inputs(module: PhysVarMixModule, batch: dict) -> torch.Tensor:
    """What the scene encoder's ego MLP received in one forward pass [frames, ego_dim]."""
    seen = []
    handle = module.model.scene_encoder.ego.register_forward_pre_hook(lambda _, args: seen.append(args[0]))
    with torch.no_grad():
        module.model(batch, torch.Generator().manual_seed(0))
    handle.remove()
    return torch.cat(seen)


def test_ego_dropout_zeroes_half_the_ego_inputs_in_training_only() -> None:
    """Ego dropout: in training about half the frames' ego vectors (7 wide) reach the encoder as zeros, none in
    evaluation; the explicit-ego-features row (the same inputs without dropout) never zeroes one."""
    module, spec = build("experiment=ablation/ego_dropout")
    batch = batch_for(spec, size=32)
    assert module.model.scene_encoder.ego_dropout == 0.5 and spec.ego_mode == "full" and spec.ego_dim == 7
    seen = ego_inputs(module.train(), batch)
    assert seen.shape == (int(batch["frame_mask"].sum()), 7) and len(seen) > 60
    zeroed = (seen == 0).all(dim=1)
    assert 0.3 < zeroed.float().mean() < 0.7
    assert not (ego_inputs(module.eval(), batch) == 0).all(dim=1).any()
    explicit = build("experiment=ablation/explicit_ego_features")[0].train()
    assert explicit.model.scene_encoder.ego_dropout == 0.0
    assert not (ego_inputs(explicit, batch) == 0).all(dim=1).any()


def test_wo_auxiliary_drops_only_the_mixture_nll_from_the_loss() -> None:
    """w/o Auxiliary: the total is L_pos + L_yaw + 0.1 L_unc + 0.01 L_KL (the paper's weights) without the
    mixture NLL, which is still computed; the paper's total adds 0.3 of it. Same weights, same terms."""
    spec = build()[1]
    batch = batch_for(spec, size=3)
    terms = {}
    for name, overrides in (("paper", ()), ("row", ("experiment=ablation/wo_auxiliary",))):
        module = build(*overrides)[0]
        with torch.no_grad():
            terms[name] = loss_of(module, batch, torch.Generator().manual_seed(2))
        if name == "row":
            assert module.criterion.weights["aux"] == 0.0
    row, paper = terms["row"], terms["paper"]
    assert all(torch.equal(row[key], paper[key]) for key in ("pos", "yaw", "unc", "kl", "aux"))
    without = row["pos"] + row["yaw"] + 0.1 * row["unc"] + 0.01 * row["kl"]
    assert row["aux"].abs() > 0.1
    assert torch.allclose(row["loss"], without, rtol=1e-6)
    assert torch.allclose(paper["loss"], without + 0.3 * row["aux"], rtol=1e-6)


def test_wo_regularization_steps_without_weight_decay() -> None:
    """w/o Regularization: an AdamW step on zero gradients leaves every weight as it is; the paper's decays each
    by lr x 0.001 (AdamW's decoupled decay; lr 0.1 and no warm-up here to make it visible)."""
    lr = 0.1
    for overrides, factor in (((), 1.0 - lr * 0.001), (("experiment=ablation/wo_regularization",), 1.0)):
        module = build("optim.warmup_steps=0", f"optim.lr={lr}", *overrides)[0]
        before = [p.detach().clone() for p in module.parameters()]
        optimizer = module.configure_optimizers()["optimizer"]
        for p in module.parameters():
            p.grad = torch.zeros_like(p)
        optimizer.step()
        assert all(torch.allclose(p, factor * b, rtol=0, atol=1e-7) for p, b in zip(module.parameters(), before,
                                                                                     strict=True)), overrides
        moved = max((p - b).abs().max().item() for p, b in zip(module.parameters(), before, strict=True))
        assert (moved > 1e-5) == (factor != 1.0), (overrides, moved)


def test_causal_switch_off_uses_only_the_newest_frame() -> None:
    module, spec = build("causal.enabled=false")
    model = module.model.eval()
    batch = batch_for(spec, size=2)
    older = dict(batch, agents=batch["agents"].clone())
    older["agents"][:, :-1] += 10.0
    with torch.no_grad():
        a, b = model(batch, torch.Generator().manual_seed(0)), model(older, torch.Generator().manual_seed(0))
    assert model.causal_network is None and torch.equal(a.mixture.mu, b.mixture.mu)


def test_lightning_fast_dev_run() -> None:
    module, spec = build()
    loader = DataLoader([batch_for(spec, size=2, seed=s) for s in range(2)], batch_size=None)
    trainer = L.Trainer(
        fast_dev_run=True,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(module, train_dataloaders=loader, val_dataloaders=loader)
    logged = set(trainer.callback_metrics)
    for stage in ("train", "val"):
        assert {f"{stage}/{name}" for name in ("loss", "pos", "yaw", "unc", "kl", "aux")} <= logged

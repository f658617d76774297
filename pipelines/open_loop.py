"""Open-loop evaluation (``python evaluate.py mode=open_loop``): validation windows of a split (unperturbed, in
order: ``window_loader``) scored against the logged future. ADE / FDE of the most probable trajectory, minADE /
minFDE and the miss rate over the kept (NMS) samples, by the same torchmetrics the training validation logs, so the
two agree; constant velocity is scored on the same windows as the reference row, into report.json and report.md."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path

import torch
from lightning import Fabric
from omegaconf import DictConfig
from torch import Tensor, nn
from torch.utils.data import DataLoader, default_collate
from tqdm import tqdm

from core.errors import InputError
from datamodules.shard_dataset import ShardWindowDataset
from modules.metrics.open_loop import OpenLoopMetrics
from modules.mixture_head import anchor_trajectory
from pipelines.closed_loop.report import summarise, write_report
from pipelines.registry import MODELS

# report.json keys of the open-loop metrics (OpenLoopMetrics names -> report names)
REPORT_KEYS = {"ade": "ade_m", "fde": "fde_m", "min_ade": "min_ade_m", "min_fde": "min_fde_m",
               "miss_rate": "miss_rate"}

# (batch, generator) -> (trajectories [B, S, T, >=2], probabilities [B, S])
Predictor = Callable[[dict[str, Tensor], torch.Generator], tuple[Tensor, Tensor]]


def model_predictor(model: nn.Module,
                    autocast: Callable[[], AbstractContextManager] = nullcontext) -> Predictor:
    """A trained model (PhysVarMix or a baseline: any whose output has ``trajectories`` [B, S, T, 3] and
    ``probs`` [B, S]) in eval mode, under ``autocast`` (the evaluation's precision): its final trajectories
    (PhysVarMix: MPC-smoothed when on; BC-perturb: its one trajectory) and their probabilities."""
    model.eval()

    def predict(batch: dict[str, Tensor], generator: torch.Generator) -> tuple[Tensor, Tensor]:
        with autocast():
            out = model(batch, generator)
        return out.trajectories, out.probs

    return predict


def constant_velocity_predictor(step_s: float) -> Predictor:
    """Straight on at the current speed and heading: one trajectory with probability 1."""

    def predict(batch: dict[str, Tensor], generator: torch.Generator) -> tuple[Tensor, Tensor]:
        x0 = batch["ego_state0"]
        trajectory = anchor_trajectory(x0, batch["target"].shape[1], step_s, "constant_velocity")
        return trajectory[:, None], x0.new_ones(len(x0), 1)

    return predict


def log_replay_predictor() -> Predictor:
    """The oracle: the logged future itself (0 everywhere by construction; a check of the pipeline)."""

    def predict(batch: dict[str, Tensor], generator: torch.Generator) -> tuple[Tensor, Tensor]:
        return batch["target"][:, None], batch["target"].new_ones(len(batch["target"]), 1)

    return predict


@torch.no_grad()
def score_open_loop(predictors: dict[str, Predictor], loader: DataLoader, seeds: Sequence[int],
                    device: torch.device, show_progress: bool) -> dict[str, list[dict[str, float]]]:
    """Per predictor, the open-loop metrics of every seed (reduced over the process group): name -> [per seed]."""
    metrics = {name: [OpenLoopMetrics().to(device) for _ in seeds] for name in predictors}
    generators = [torch.Generator(device).manual_seed(seed) for seed in seeds]
    for batch in tqdm(loader, desc="open loop", unit="batch", disable=not show_progress):
        batch = {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}
        for name, predict in predictors.items():
            for metric, generator in zip(metrics[name], generators, strict=True):
                trajectories, probs = predict(batch, generator)
                metric.update(trajectories.float(), probs.float(), batch["target"], batch["target_mask"])
    return {name: [{REPORT_KEYS[k]: float(v) for k, v in m.compute().items() if k in REPORT_KEYS}
                   for m in per_seed] for name, per_seed in metrics.items()}


def window_loader(split_dir: Path, fc, features: dict, sample_stride: int, batch_size: int,
                  logs: list[str] | None) -> DataLoader:
    """Every ``sample_stride``-th window of the split in order, unperturbed (each rank of the process group
    takes its own contiguous share, as in training validation)."""
    dataset = ShardWindowDataset(str(split_dir), fc, 0.0, features["lane_points"], features["crosswalk_points"],
                                 shuffle=False, seed=0, sample_stride=sample_stride, logs=logs)
    if len(dataset) == 0:
        raise InputError(f"{split_dir}: no window to evaluate (sample_stride {sample_stride})")
    return DataLoader(dataset, batch_size=batch_size, collate_fn=default_collate)


def evaluate_open_loop(cfg: DictConfig, fabric: Fabric, model, fc, features: dict, split_dir: Path,
                       meta: dict) -> None:
    """The policy and constant velocity on the same unperturbed validation windows."""
    loader = window_loader(split_dir, fc, features, cfg.open_loop.sample_stride, cfg.open_loop.batch_size, meta["logs"])
    step_s = features["future_step_s"]
    policy = meta["policy"]
    predictors = {"constant_velocity": constant_velocity_predictor(step_s)}  # the reference, or the policy itself
    if policy in MODELS:
        predictors[policy] = model_predictor(model, fabric.autocast)
    elif policy == "log_replay":
        predictors["log_replay"] = log_replay_predictor()
    per_seed = score_open_loop(predictors, loader, cfg.seeds, fabric.device, fabric.global_rank == 0)
    if fabric.global_rank == 0:
        meta = {**meta, "num_windows": len(loader.dataset) * fabric.world_size,
                "sample_stride": cfg.open_loop.sample_stride, "per_seed": per_seed[policy]}
        references = {name: summarise(rows) for name, rows in per_seed.items() if name != policy}
        write_report(Path(cfg.paths.run_dir), summarise(per_seed[policy]), meta, None, [], references)

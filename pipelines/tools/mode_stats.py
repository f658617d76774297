"""``python -m pipelines.tools.mode_stats CKPT``: what a checkpoint's mixture looks like on its run's validation
windows (docs/learning.md's diagnosis): the open-loop errors beside constant velocity's, how far the most
probable mode's and the smoothed trajectory's 3 s endpoints lie from the ego against the logged one's, the
sigmas of the most and least probable modes, the share of log-variances at the clamp and the top weight.
Prints one JSON line."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from core.errors import InputError, one_line_errors
from datamodules.shard_datamodule import ShardDataModule
from modules.metrics.open_loop import OpenLoopMetrics
from pipelines.open_loop import constant_velocity_predictor
from pipelines.registry import load_checkpoint
from pipelines.run_config import read_run_config, run_config_beside


def validation_datamodule(cfg: DictConfig, config: Path) -> ShardDataModule:
    """The run's shard datamodule, built here from the saved section's plain values: the section's ``_target_`` is
    checked against the one class it may name, never imported or called."""
    if not OmegaConf.is_dict(cfg.get("datamodule")):
        raise InputError(f"{config}: the run's config has no datamodule section")
    section = OmegaConf.to_container(cfg.datamodule)
    target = section.pop("_target_", None)
    expected = f"{ShardDataModule.__module__}.{ShardDataModule.__qualname__}"
    if target != expected:
        raise InputError(f"{config}: datamodule._target_ must be {expected}, got {target!r}")
    try:
        return ShardDataModule(**section)
    except (TypeError, KeyError) as err:
        raise InputError(f"{config}: the datamodule section does not fit {expected} ({err})") from None


@torch.no_grad()
def mode_stats(ckpt: Path, batches: int) -> dict[str, object]:
    """The statistics over the first ``batches`` validation batches of the checkpoint's training run."""
    if not ckpt.is_file():
        raise InputError(f"checkpoint not found: {ckpt}")
    config = run_config_beside(ckpt)
    if not config.is_file():
        raise InputError(f"{config}: the checkpoint's training config is missing (train.py writes it)")
    cfg = read_run_config(config)
    datamodule = validation_datamodule(cfg, config)
    module = load_checkpoint(ckpt)
    if module.policy != "physvarmix":
        raise InputError(f"{ckpt}: a {module.policy} checkpoint has no mixture to describe (PhysVarMix's only)")
    model = module.model.eval()
    constant_velocity = constant_velocity_predictor(cfg.features.future_step_s)
    metrics = {"model": OpenLoopMetrics(), "constant_velocity": OpenLoopMetrics()}
    stats: dict[str, list[float]] = {k: [] for k in ("mode_end_m", "smoothed_end_m", "logged_end_m",
                                                     "top_sigma_m", "low_sigma_m", "clamped", "top_pi")}
    generator = torch.Generator().manual_seed(0)
    for i, batch in enumerate(datamodule.val_dataloader()):
        if i >= batches:
            break
        out = model(batch, generator)
        metrics["model"].update(out.trajectories, out.probs, batch["target"], batch["target_mask"])
        metrics["constant_velocity"].update(*constant_velocity(batch, generator), batch["target"],
                                            batch["target_mask"])
        mixture, x0 = out.mixture, batch["ego_state0"]
        rows = torch.arange(len(x0))
        top, low = mixture.pi.argmax(dim=1), mixture.pi.argmin(dim=1)
        full = batch["target_mask"][:, -1]  # windows whose 3 s endpoint is logged
        for name, points in (("mode_end_m", mixture.mu[rows, top, -1]), ("smoothed_end_m", out.trajectories[:, 0, -1]),
                             ("logged_end_m", batch["target"][:, -1])):
            stats[name] += (points[:, :2] - x0[:, :2]).norm(dim=-1)[full].tolist()
        stats["top_sigma_m"] += mixture.sigma[rows, top, :, :2].flatten(1).median(dim=1).values.tolist()
        stats["low_sigma_m"] += mixture.sigma[rows, low, :, :2].flatten(1).median(dim=1).values.tolist()
        stats["clamped"] += (mixture.log_var >= model.head.log_var_max - 0.5).float().mean(dim=(1, 2, 3)).tolist()
        stats["top_pi"] += mixture.pi.max(dim=1).values.tolist()
    return {"ckpt": str(ckpt),
            **{name: {k: round(float(v), 3) for k, v in m.compute().items()} for name, m in metrics.items()},
            **{f"median_{k}": round(float(np.median(v)), 3) for k, v in stats.items() if v}}


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.mode_stats", description=__doc__)
    parser.add_argument("ckpt", type=Path, help="a train.py checkpoint (its run's config_resolved.yaml beside)")
    parser.add_argument("--batches", type=int, default=10, help="validation batches to read (default 10)")
    args = parser.parse_args()
    with one_line_errors():
        print(json.dumps(mode_stats(args.ckpt, args.batches)))


if __name__ == "__main__":
    main()

"""One ring-road method trained and driven: shared by the experiment (``python -m pipelines.ring_road``) and the
seed study (``python -m pipelines.ring_road.study``)."""

from __future__ import annotations

import warnings
from pathlib import Path

import lightning as L
import torch
from hydra.utils import instantiate
from lightning.pytorch.loggers import CSVLogger
from omegaconf import DictConfig, OmegaConf

from modules.ring_road.policy import RingPolicy
from pipelines.ring_road.evaluation import closed_loop, start_histories


def train(name: str, method: DictConfig, cfg: DictConfig, run_dir: Path) -> RingPolicy:
    """Fit one method from a fresh seed; its CSV log goes to run_dir/logs/<name>/."""
    L.seed_everything(cfg.seed, verbose=False)
    datamodule = instantiate(OmegaConf.merge(cfg.data, method.get("data", {})))
    module = instantiate(method.module)
    logger = CSVLogger(run_dir, name="logs", version=name)
    trainer = instantiate(cfg.trainer, logger=logger)
    with warnings.catch_warnings():  # the stream is generated in-process: no loader workers to add
        warnings.filterwarnings("ignore", ".*does not have many workers.*")
        trainer.fit(module, datamodule=datamodule)
    return module.eval()


def evaluate(module: RingPolicy, cfg: DictConfig, carry_state: bool = False) -> torch.Tensor:
    """Closed-loop poses [R, steps + 1, 3] from the shared seeded starts; sampling seeded per method alike.
    ``carry_state``: PhysVarMix's MPC end state carried from step to step (``carried_state_step``)."""
    e = cfg.evaluation
    starts = start_histories(e.radius, e.repetitions, cfg.data.history_steps, e.seed)
    generator = torch.Generator().manual_seed(e.seed)

    def policy(history: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        return module.act(history, radius, generator)

    step = module.carried_state_step(generator) if carry_state else policy
    return closed_loop(step, starts, e.radius, e.steps)

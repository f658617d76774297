"""One training run from its config (train.py's work, importable by the tools and tests): builds the datamodule,
the LightningModule, the logger and callbacks, saves the resolved config in the run folder, trains, and prints a
summary line."""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import lightning as L
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from lightning.pytorch.loggers import WandbLogger
from omegaconf import DictConfig, OmegaConf

from core.atomic import write_text_atomic
from core.errors import InputError
from modules.lightning_module import read_checkpoint
from pipelines.cpu_runtime import keep_freed_memory, use_threads
from pipelines.resume import find_resume
from pipelines.setting_checks import check_resumable, check_train_settings

# Known-harmless library warnings during training, each filtered by its exact message (all others still show).
HARMLESS_WARNINGS = (
    # Lightning warns that an IterableDataset's __len__ may be wrong with several workers: ours splits its samples
    # exactly over ranks and workers (datamodules/shard_dataset.py), so its __len__ holds.
    (r"Your `IterableDataset` has `__len__` defined\.", UserWarning),
    # Lightning 2.6's own pytree helper builds torch's LeafSpec, deprecated since torch 2.10: nothing of ours.
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning),
)
# Resuming, ModelCheckpoint warns that checkpoints/ is not empty: it holds the run's checkpoints we resume from.
RESUMING_WARNINGS = ((r"Checkpoint directory .* exists and is not empty\.", UserWarning),)

SUMMARY_METRICS = ("val/loss", "val/min_ade", "val/min_fde", "val/miss_rate")


def build(node: DictConfig, **kwargs: Any) -> Any:
    """Hydra's ``instantiate``, except that an ``InputError`` of the target (a bad setting) stays one: Hydra wraps
    every error of a target in its InstantiationException."""
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as err:
        if isinstance(err.__cause__, InputError):
            raise err.__cause__ from None
        raise


@contextmanager
def harmless_warnings_filtered(resuming: bool) -> Iterator[None]:
    with warnings.catch_warnings():
        for message, category in HARMLESS_WARNINGS + (RESUMING_WARNINGS if resuming else ()):
            warnings.filterwarnings("ignore", message=message, category=category)
        yield


def duration(seconds: float) -> str:
    """``6m12s``-style."""
    minutes, secs = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m{secs:02d}s" if hours else f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


def summary_line(trainer: L.Trainer, start_step: int, seconds: float) -> str:
    """``trained 1000 steps in 6m12s: val/loss 1.234, val/min_ade 0.43`` (the last validation's metrics)."""
    steps = trainer.global_step - start_step
    resumed = f" (resumed at step {start_step})" if start_step else ""
    metrics = [f"{k} {float(trainer.callback_metrics[k]):.4g}" for k in SUMMARY_METRICS
               if k in trainer.callback_metrics]
    return (f"trained {steps} step{'' if steps == 1 else 's'}{resumed} in {duration(seconds)}: "
            f"{', '.join(metrics) or 'no validation'}")


def train(cfg: DictConfig) -> Path:
    """Train as configured; returns the run folder (``paths.run_dir``)."""
    run_dir = Path(cfg.paths.run_dir)
    check_train_settings(cfg)
    use_threads(cfg.get("threads"))
    keep_freed_memory()  # the steps reuse the heap, not page their working set in afresh (pipelines/cpu_runtime.py)
    L.seed_everything(cfg.seed, workers=True)
    shards = Path(cfg.datamodule.shards_dir)
    if not (shards / cfg.datamodule.train_split).is_dir():
        raise InputError(f"no shards at {shards / cfg.datamodule.train_split}: run `make preprocess` first")
    resume = find_resume(cfg, run_dir)  # before anything is written into the run folder
    datamodule = build(cfg.datamodule, _convert_="all")
    model = build(cfg.model, _convert_="all")
    if resume is not None:  # another model's or size's weights: one line here, not a RuntimeError inside fit
        check_resumable(read_checkpoint(resume.path), resume.path, model.state_dict())
    logger = build(cfg.logger)
    callbacks = [build(c) for c in cfg.callbacks.values()]
    trainer = build(cfg.trainer, logger=logger, callbacks=callbacks, default_root_dir=str(run_dir))
    datamodule.per_device_batch(trainer.world_size)  # a bad global batch fails here, before any process starts
    if trainer.is_global_zero:  # atomic: the other ranks of a requeued job may be reading it (find_resume)
        write_text_atomic(run_dir / "config_resolved.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    start = time.monotonic()
    with harmless_warnings_filtered(resuming=resume is not None):
        trainer.fit(model, datamodule=datamodule, ckpt_path=resume and resume.path, weights_only=True)
    if isinstance(logger, WandbLogger) and trainer.is_global_zero:
        logger.experiment.finish()  # flushes the offline run folder (summary, history) before we return
    if trainer.is_global_zero:
        print(summary_line(trainer, resume.global_step if resume else 0, time.monotonic() - start), flush=True)
    return run_dir

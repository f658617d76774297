"""``python train.py``: train PhysVarMix on the shards of a dataset (Hydra; see conf/train.yaml).

Builds the datamodule, the LightningModule, the logger and callbacks from the config, saves the resolved
config in the run folder, trains, and prints a summary line and then the run folder as the last line. An
expected failure (missing shards, a bad setting, a foreign checkpoint) is one ``error:`` line and exit 1.
"""

from __future__ import annotations

import os

# Read once, when torch loads its OpenMP runtime, so set before the imports below: threads that sleep at a
# barrier instead of spinning (pipelines/cpu_runtime.py; an OMP_WAIT_POLICY in the environment wins).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import sys
import time
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from lightning.pytorch.loggers import WandbLogger
from omegaconf import DictConfig, ListConfig, OmegaConf

from modules.lightning_module import read_checkpoint
from core.atomic import write_text_atomic
from core.config import CONF_DIR, hydra_entry
from pipelines.cpu_runtime import keep_freed_memory, use_threads
from core.errors import InputError, one_line_errors
from pipelines.run_config import read_run_config
from pipelines.setting_checks import check_resumable, check_train_settings

# What a run folder's weights depend on: auto_resume continues a folder only if its config_resolved.yaml agrees
# on these. Everything else may differ, so a run can be extended (trainer.max_steps), moved to other devices or
# paths, or given more dataloader workers.
RESUME_KEYS = ("model", "features", "seed", "dataset.name", "dataset.train_split", "dataset.log_splits.train",
               "datamodule.global_batch_size", "datamodule.sample_stride", "datamodule.fixed_windows")

# conf/train.yaml's optional config groups: Hydra silently skips an option that does not exist.
OPTIONAL_GROUPS = ("size", "experiment", "recipe")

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


@dataclass(frozen=True)
class Resume:
    path: str
    global_step: int


def check_choices(choices: Mapping[str, Any]) -> None:
    """A mistyped ``experiment=``, ``size=`` or ``recipe=`` is an error listing the options, not a default run."""
    for group in OPTIONAL_GROUPS:
        choice = choices.get(group)
        if choice is not None and not (CONF_DIR / group / f"{choice}.yaml").is_file():
            options = sorted(str(p.relative_to(CONF_DIR / group).with_suffix(""))
                             for p in (CONF_DIR / group).rglob("*.yaml"))
            raise InputError(f"unknown {group} {choice!r}: conf/{group}/ has {', '.join(options)}")


def _leaves(value: Any, key: str) -> dict[str, Any]:
    """A config value as {dotted key: plain leaf value}."""
    if isinstance(value, DictConfig | ListConfig):
        value = OmegaConf.to_container(value, resolve=True)
    if isinstance(value, dict) and value:
        return {k: v for name, item in value.items() for k, v in _leaves(item, f"{key}.{name}").items()}
    return {key: value}


def config_differences(saved: DictConfig, cfg: DictConfig) -> list[str]:
    """``key: saved value there, new value here`` for every RESUME_KEYS leaf on which the two configs differ."""
    out = []
    for key in RESUME_KEYS:
        old, new = _leaves(OmegaConf.select(saved, key), key), _leaves(OmegaConf.select(cfg, key), key)
        out += [f"{k}={old.get(k)!r} there, {new.get(k)!r} here" for k in {**old, **new} if old.get(k) != new.get(k)]
    return out


def _readable(path: Path) -> Resume:
    """A checkpoint of the run folder itself, read safely; a truncated or foreign one says to remove it."""
    try:
        return Resume(str(path), int(read_checkpoint(path)["global_step"]))
    except InputError as err:
        raise InputError(f"{err}. auto_resume continues this run folder from it: remove {path} (or pass "
                         "auto_resume=false) to go on without it") from None


def _resume(cfg: DictConfig, run_dir: Path) -> Resume | None:
    if cfg.ckpt_path is not None:
        return Resume(str(cfg.ckpt_path), int(read_checkpoint(cfg.ckpt_path)["global_step"]))
    own = [p for p in [run_dir / "checkpoints" / "last.ckpt", *run_dir.glob("hpc_ckpt_*.ckpt")] if p.is_file()]
    if not cfg.get("auto_resume", True) or not own:
        return None
    # The furthest trained, not the newest file: a copied folder (cp -r) gives every file a new mtime.
    candidates = [(_readable(p), p.stat().st_mtime) for p in own]
    newest = max(candidates, key=lambda c: (c[0].global_step, c[1]))[0]
    saved = run_dir / "config_resolved.yaml"
    if saved.is_file() and (differences := config_differences(read_run_config(saved), cfg)):
        more = f" (and {len(differences) - 1} more)" if len(differences) > 1 else ""
        raise InputError(f"{run_dir} holds a run of another config, not resumed: {differences[0]}{more} "
                         f"({saved.name}); choose another run folder, or pass auto_resume=false to start afresh here")
    print(f"resuming from {newest.path} (step {newest.global_step})", file=sys.stderr)
    return newest


def resume_from(cfg: DictConfig, run_dir: Path) -> str | None:
    """The checkpoint to resume from: ``ckpt_path`` if given, else (``auto_resume``) the furthest trained (by
    global step) of the run folder's own last.ckpt and the hpc_ckpt_<n>.ckpt Lightning saves on SLURM's requeue
    signal, so a requeued job rerun into the same folder (SLURM: hydra.run.dir fixed) picks up where it stopped.
    Every checkpoint is read safely first (``read_checkpoint``: a foreign, unsafe or truncated file is a one-line
    error), and the run folder's is resumed only if its saved config agrees on ``RESUME_KEYS``."""
    resume = _resume(cfg, run_dir)
    return resume.path if resume else None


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
    resume = _resume(cfg, run_dir)  # before anything is written into the run folder
    datamodule = build(cfg.datamodule, _convert_="all")
    model = build(cfg.model, _convert_="all")
    if resume is not None:  # another model's or size's weights: one line here, not a RuntimeError inside fit
        check_resumable(read_checkpoint(resume.path), resume.path, model.state_dict())
    logger = build(cfg.logger)
    callbacks = [build(c) for c in cfg.callbacks.values()]
    trainer = build(cfg.trainer, logger=logger, callbacks=callbacks, default_root_dir=str(run_dir))
    datamodule.per_device_batch(trainer.world_size)  # a bad global batch fails here, before any process starts
    if trainer.is_global_zero:  # atomic: the other ranks of a requeued job may be reading it (_resume)
        write_text_atomic(run_dir / "config_resolved.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    start = time.monotonic()
    with harmless_warnings_filtered(resuming=resume is not None):
        trainer.fit(model, datamodule=datamodule, ckpt_path=resume and resume.path, weights_only=True)
    if isinstance(logger, WandbLogger) and trainer.is_global_zero:
        logger.experiment.finish()  # flushes the offline run folder (summary, history) before we return
    if trainer.is_global_zero:
        print(summary_line(trainer, resume.global_step if resume else 0, time.monotonic() - start), flush=True)
    return run_dir


@hydra_entry("train")
def main(cfg: DictConfig) -> None:
    with one_line_errors():
        check_choices(HydraConfig.get().runtime.choices)
        run_dir = train(cfg)
    print(run_dir)


if __name__ == "__main__":
    main()

"""Which checkpoint a training run continues from: the one the user names, or (``auto_resume``) the run folder's
own furthest trained one, and only if the folder's saved config agrees on what the weights depend on."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from core.errors import InputError
from modules.lightning_module import read_checkpoint
from pipelines.run_config import read_run_config

# What a run folder's weights depend on: auto_resume continues a folder only if its config_resolved.yaml agrees
# on these. Everything else may differ, so a run can be extended (trainer.max_steps), moved to other devices or
# paths, or given more dataloader workers.
RESUME_KEYS = ("model", "features", "seed", "dataset.name", "dataset.train_split", "dataset.log_splits.train",
               "datamodule.global_batch_size", "datamodule.sample_stride", "datamodule.fixed_windows")


@dataclass(frozen=True)
class Resume:
    path: str
    global_step: int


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


def find_resume(cfg: DictConfig, run_dir: Path) -> Resume | None:
    """``resume_from`` with the checkpoint's global step, which the training summary counts from."""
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
    resume = find_resume(cfg, run_dir)
    return resume.path if resume else None

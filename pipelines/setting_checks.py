"""Checks of what a user types and what a checkpoint holds, run before the trainer, wandb or any DDP process
starts (train.py, evaluate.py, preprocessing): a mistyped Trainer key, a string where a count belongs, a batch size
of 0, or another model's checkpoint would otherwise surface as Hydra's "Error in call to target", a RuntimeError
deep in Lightning or an internal numpy message."""

from __future__ import annotations

import difflib
import inspect
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from core.config import CONF_DIR
from core.errors import InputError

# conf/train.yaml's optional config groups: Hydra silently skips an option that does not exist.
OPTIONAL_GROUPS = ("size", "experiment", "recipe")

# Trainer arguments that count something (steps, batches, processes): integers, not booleans or strings.
_TRAINER_INTEGERS = ("max_steps", "min_steps", "max_epochs", "min_epochs", "num_nodes", "accumulate_grad_batches",
                     "log_every_n_steps", "num_sanity_val_steps", "check_val_every_n_epoch")
# Trainer arguments that take a count or a fraction.
_TRAINER_NUMBERS = ("val_check_interval", "limit_train_batches", "limit_val_batches", "limit_test_batches",
                    "gradient_clip_val")


def is_integer(value: Any) -> bool:
    """An int that is not a bool (YAML's ``true`` passes ``isinstance(value, int)``)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def check_trainer(trainer: DictConfig) -> None:
    """Every key of the trainer section is a ``lightning.Trainer`` argument, and the counting ones are numbers."""
    import lightning as L  # here, not at the top: preprocessing imports this module and never needs torch

    known = set(inspect.signature(L.Trainer.__init__).parameters) - {"self"}
    for key in trainer:
        if key.startswith("_"):
            continue
        if key not in known:
            close = difflib.get_close_matches(key, sorted(known), n=1)
            hint = f" (did you mean trainer.{close[0]}?)" if close else ""
            raise InputError(f"trainer.{key} is not an argument of lightning.Trainer{hint}")
    for key in _TRAINER_INTEGERS:
        value = trainer.get(key)
        if value is not None and not is_integer(value):
            raise InputError(f"trainer.{key} must be an integer, got {value!r}")
    for key in _TRAINER_NUMBERS:
        value = trainer.get(key)
        if value is not None and not _is_number(value):
            raise InputError(f"trainer.{key} must be a number, got {value!r}")


def check_choices(choices: Mapping[str, Any]) -> None:
    """A mistyped ``experiment=``, ``size=`` or ``recipe=`` is an error listing the options, not a default run."""
    for group in OPTIONAL_GROUPS:
        choice = choices.get(group)
        if choice is not None and not (CONF_DIR / group / f"{choice}.yaml").is_file():
            options = sorted(str(p.relative_to(CONF_DIR / group).with_suffix(""))
                             for p in (CONF_DIR / group).rglob("*.yaml"))
            raise InputError(f"unknown {group} {choice!r}: conf/{group}/ has {', '.join(options)}")


def check_train_settings(cfg: DictConfig) -> None:
    """The settings a user types, checked as a whole before anything is built."""
    if not is_integer(cfg.seed):
        raise InputError(f"seed must be an integer, got {cfg.seed!r}")
    batch = OmegaConf.select(cfg, "datamodule.global_batch_size")
    if not is_integer(batch) or batch < 1:
        raise InputError(f"datamodule.global_batch_size must be a positive integer, got {batch!r}")
    workers = OmegaConf.select(cfg, "datamodule.num_workers")
    if not is_integer(workers) or workers < 0:
        raise InputError(f"datamodule.num_workers must be an integer >= 0, got {workers!r}")
    check_trainer(cfg.trainer)


def check_resumable(checkpoint: Mapping[str, Any], path: str | Path, own: Mapping[str, Any]) -> None:
    """A checkpoint's weights fit the model this config builds (``own``: its state dict): the same parameter names
    and shapes. Resuming another model's or another size's checkpoint is one line naming the first difference."""
    from modules.planning_module import POLICY_KEY  # as lightning above: torch only where a checkpoint is

    theirs = checkpoint["state_dict"]
    missing = [k for k in own if k not in theirs]
    extra = [k for k in theirs if k not in own]
    shapes = [k for k in own if k in theirs and tuple(theirs[k].shape) != tuple(own[k].shape)]
    if not (missing or extra or shapes):
        return
    if shapes:
        first = f"{shapes[0]} is {tuple(theirs[shapes[0]].shape)} there, {tuple(own[shapes[0]].shape)} here"
    elif missing:
        first = f"it lacks {missing[0]}"
    else:
        first = f"it holds {extra[0]}, which this model has not"
    policy = checkpoint.get(POLICY_KEY)
    which = f" (a {policy} checkpoint)" if isinstance(policy, str) else ""
    count = len(missing) + len(extra) + len(shapes)
    raise InputError(f"{path}: its weights do not fit the model of this config{which}: {first} ({count} "
                     "difference(s)); pass the experiment / size it was trained with, or train afresh")


# Feature settings that count frames or points (their minimum), and the ones that are lengths in metres or seconds.
_FEATURE_COUNTS = {"history_frames": 1, "lane_points": 2, "crosswalk_points": 2, "future_steps": 1}
_FEATURE_POSITIVE = ("agent_radius_m", "lane_radius_m", "crosswalk_radius_m", "future_step_s", "frame_rate_hz")


def check_features(features: Mapping[str, Any]) -> None:
    """The feature config (conf/features) as preprocessing and the loaders need it: counts at their minimum (a
    polyline has two points at least), radii and rates positive."""
    for key, least in _FEATURE_COUNTS.items():
        value = features.get(key)
        if not is_integer(value) or value < least:
            raise InputError(f"features.{key} must be an integer >= {least}, got {value!r}")
    for key in _FEATURE_POSITIVE:
        value = features.get(key)
        if not _is_number(value) or value <= 0:
            raise InputError(f"features.{key} must be a positive number, got {value!r}")


def check_preprocess_settings(cfg: DictConfig, features: Mapping[str, Any]) -> None:
    """Preprocessing's own settings and the feature config, before any unit is planned."""
    if not is_integer(cfg.num_workers) or cfg.num_workers < 1:
        raise InputError(f"num_workers must be a positive integer, got {cfg.num_workers!r}")
    for key in ("shard_index", "num_shards"):
        if not is_integer(cfg[key]):
            raise InputError(f"{key} must be an integer, got {cfg[key]!r}")
    check_features(features)

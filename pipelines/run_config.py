"""A run folder's saved config (``config_resolved.yaml`` beside a checkpoint) read as data, never as code.

train.py and evaluate.py save the config resolved, so a genuine one holds plain values only. A run folder may come
from anyone (a download, a shared disk), and the file is YAML a user can edit: instantiating its ``_target_`` keys
would run any importable callable (Hydra's blocklist stops ``os.system``, not ``shutil.copyfile``), and resolving
its interpolations would read the environment (``${oc.env:...}``) into reports. So the file is loaded with a safe
YAML loader, refused whole if any value is an interpolation, returned read-only, and the tools take the few plain
values they need from it, checked (``run_seed``, ``run_dataset``); nothing here calls ``instantiate``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from omegaconf import DictConfig, OmegaConf

from core.config import CONF_DIR
from core.errors import InputError

RUN_CONFIG = "config_resolved.yaml"


def _first_interpolation(node: Any, key: str = "") -> tuple[str, str] | None:
    """(dotted key, value) of the first string holding ``${``, depth first; None if there is none."""
    if isinstance(node, dict):
        for name, value in node.items():
            found = _first_interpolation(value, f"{key}.{name}" if key else str(name))
            if found:
                return found
    elif isinstance(node, list):
        for index, value in enumerate(node):
            found = _first_interpolation(value, f"{key}[{index}]")
            if found:
                return found
    elif isinstance(node, str) and "${" in node:
        return key, node
    return None


def read_run_config(path: Path) -> DictConfig:
    """The saved config at ``path`` as a read-only DictConfig of plain values. A file that cannot be read, is not
    YAML, is not a mapping or holds an interpolation is one ``InputError`` naming it."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as err:
        raise InputError(f"{path}: the run's config cannot be read ({err.strerror or err})") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or type(err).__name__
        raise InputError(f"{path}: the run's config is not valid YAML{where} ({problem}); train.py writes it, "
                         "restore or remove it") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: the run's config must be a mapping of settings, got {type(data).__name__}")
    found = _first_interpolation(data)
    if found:
        raise InputError(f"{path}: {found[0]} holds the interpolation {found[1]!r}; a saved run config is resolved "
                         "data and is never resolved or instantiated here: remove it or save the run again")
    try:
        cfg = OmegaConf.create(data)
    except Exception as err:  # a YAML tag or value OmegaConf cannot hold (a timestamp, a binary blob)
        raise InputError(f"{path}: the run's config holds a value that is not a plain setting "
                         f"({type(err).__name__})") from None
    OmegaConf.set_readonly(cfg, True)
    return cfg


def run_config_beside(ckpt: str | Path) -> Path:
    """Where train.py saves a checkpoint's config: two levels up, in the run folder."""
    return Path(ckpt).parent.parent / RUN_CONFIG


def run_seed(cfg: DictConfig, path: Path) -> int | None:
    """The run's training seed: an integer (not a boolean) or absent."""
    seed = cfg.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise InputError(f"{path}: seed must be an integer, got {seed!r}")
    return seed


def run_dataset(cfg: DictConfig, path: Path) -> str | None:
    """The run's dataset name, one of the project's ``conf/dataset`` entries, or absent."""
    name = OmegaConf.select(cfg, "dataset.name")
    known = sorted(p.stem for p in (CONF_DIR / "dataset").glob("*.yaml"))
    if name is not None and name not in known:
        raise InputError(f"{path}: dataset.name must be one of {', '.join(known)}, got {name!r}")
    return name


def run_max_steps(cfg: DictConfig, path: Path) -> int:
    """The run's ``trainer.max_steps``: a positive integer."""
    steps = OmegaConf.select(cfg, "trainer.max_steps")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise InputError(f"{path}: trainer.max_steps must be a positive integer, got {steps!r}")
    return steps


def training_run(ckpt: str | None) -> dict:
    """The checkpoint's training run (train.py saves its config two levels up): its folder, seed, dataset and
    Table 2 row, so that ``python -m pipelines.tables`` can group evaluation reports by ablation row. The saved
    config is read as data (``read_run_config``): nothing in it is resolved or instantiated."""
    config = run_config_beside(ckpt) if ckpt else None
    if config is None or not config.is_file():
        return {}
    train_cfg = read_run_config(config)
    row = train_cfg.get("ablation_row")
    if row is not None and not isinstance(row, str):
        raise InputError(f"{config}: ablation_row must be a string, got {row!r}")
    return {"train_run": str(config.parent), "train_seed": run_seed(train_cfg, config),
            "train_dataset": run_dataset(train_cfg, config), "ablation_row": row}

"""The Hydra config tree's one home: entry points, tests and benchmarks compose through here, so the config
root and Hydra's version base are stated once. It imports nothing of the project (``modules.summary`` uses it)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import hydra
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"
VERSION_BASE = "1.3"


def compose_config(name: str, overrides: Sequence[str] = (), return_hydra_config: bool = False) -> DictConfig:
    """The config ``name`` ("train", "evaluate", "preprocess", "ring_road/main") as the command line would
    build it with ``overrides``."""
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=VERSION_BASE):
        return compose(config_name=name, overrides=list(overrides), return_hydra_config=return_hydra_config)


def hydra_entry(name: str) -> Callable:
    """``@hydra_entry("train")``: ``hydra.main`` on the config ``name`` of the tree."""
    return hydra.main(config_path=str(CONF_DIR), config_name=name, version_base=VERSION_BASE)

"""Shared by the preprocessing tests: compose the Hydra config and compare output trees."""

from __future__ import annotations

import hashlib
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

CONF = Path(__file__).resolve().parents[1] / "conf"


def preprocess_config(*overrides: str) -> DictConfig:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="preprocess", overrides=["progress=false", *overrides])


def tree_digest(root: Path) -> dict[str, str]:
    """Every visible file under ``root`` (part files, records, manifests) with its sha256."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.startswith(".")}

"""Shared by the preprocessing tests: compose the Hydra config and compare output trees."""

from __future__ import annotations

import hashlib
from pathlib import Path

from omegaconf import DictConfig

from core.config import compose_config


def preprocess_config(*overrides: str) -> DictConfig:
    return compose_config("preprocess", ["progress=false", *overrides])


def tree_digest(root: Path) -> dict[str, str]:
    """Every visible file under ``root`` (part files, records, manifests) with its sha256."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.startswith(".")}

"""What a release reader must provide to be preprocessed: the ``DatasetAdapter`` protocol, the ``Unit`` of work
it plans, and the ``SceneError`` it raises for a scene it cannot convert. ``make_adapter`` names the adapters.

A *unit* is the smallest piece converted on its own: a chunk-aligned block of Lyft scenes, one nuPlan log, or
one map. Every unit writes its own part files, so the output does not depend on how units are spread over
workers or machines.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from importlib import import_module
from pathlib import Path
from typing import Protocol

from core.errors import InputError
from core.scene import MapRecord, SceneRecord

MAP_SPLIT = "maps"
# dataset config ``name`` -> "module:class" of its adapter (imported on use: a reader's imports cost seconds)
ADAPTERS = {"lyft": "pipelines.datasets.lyft.dataset:LyftDataset",
            "nuplan": "pipelines.datasets.nuplan.dataset:NuplanDataset"}


class SceneError(InputError):
    """A scene that cannot be converted; the message is the one-line reason recorded in the manifest."""


@dataclass(frozen=True)
class Unit:
    key: str  # unique within the dataset; names the part files
    split: str  # a data split, or MAP_SPLIT
    source: str  # the file or store it reads
    fingerprint: str  # cheap identity of the source (sizes, mtimes): a changed source is redone
    params: tuple = ()


class DatasetAdapter(Protocol):
    """A release behind the preprocessing driver, built as ``Adapter(cfg, features)`` from the dataset config
    group (``conf/dataset/<name>.yaml``, as a dict) and the feature settings."""

    name: str

    def plan(self) -> tuple[list[Unit], list[tuple[str, str, str]]]:
        """Units (maps first, then scene units of every configured split) and (split, source, reason) for
        sources that cannot be used. A ``MAP_SPLIT`` entry is a note, not a failure: a map converted empty
        under ``allow_missing_map`` (recorded in the maps manifest, never raised under ``on_error=raise``)."""
        ...

    def load_map(self, map_id: str) -> MapRecord:
        """The map a unit's scenes refer to (cached: called once per unit)."""
        ...

    def read_unit(self, unit: Unit) -> tuple[list[SceneRecord], list[tuple[str, str]]]:
        """A scene unit's records and (scene, reason) for the scenes skipped."""
        ...

    def sources(self, split: str) -> list[Path]:
        """The release files a split's shards come from (``MAP_SPLIT``: the map files), hashed in the manifest."""
        ...


def make_adapter(cfg: dict, features: dict) -> DatasetAdapter:
    """The adapter of the dataset config ``cfg`` (its ``name`` picks it from ``ADAPTERS``)."""
    name = cfg["name"]
    if name not in ADAPTERS:
        raise InputError(f"dataset.name: unknown dataset '{name}' (expected {' or '.join(ADAPTERS)})")
    module, cls = ADAPTERS[name].split(":")
    return getattr(import_module(module), cls)(cfg, features)


def quick_fingerprint(path: Path) -> str:
    """Sizes and modification times of a file or of every file under a directory (a zarr store)."""
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    digest = hashlib.sha256()
    for p in files:
        st = p.stat()
        digest.update(f"{p.relative_to(path) if path.is_dir() else p.name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return digest.hexdigest()[:32]

"""Lyft as a preprocessing dataset: plan chunk-aligned scene blocks per split and convert them."""

from __future__ import annotations

import logging
from functools import lru_cache
from pathlib import Path

from core.errors import InputError
from core.scene import MapRecord, SceneRecord, min_scene_frames
from pipelines.datasets.adapter import MAP_SPLIT, Unit, quick_fingerprint
from pipelines.datasets.lyft.reader import LyftZarr, read_block, read_world_to_ecef
from pipelines.datasets.lyft.semantic_map import LyftMap, read_semantic_map

log = logging.getLogger(__name__)
MAP_ID = "lyft_semantic_map"


class LyftDataset:
    """The Lyft readers as a ``DatasetAdapter`` of the generic preprocessing driver."""

    name = "lyft"

    def __init__(self, cfg: dict, features: dict):
        self.cfg, self.features = cfg, features
        self.root = Path(cfg["root"])
        self.map_path = Path(cfg["map_path"])
        if not self.map_path.is_file() and not cfg.get("allow_missing_map", False):
            raise InputError(f"missing map: no semantic map at {self.map_path} "
                             "(set dataset.allow_missing_map=true to convert without map polylines)")

    def plan(self) -> tuple[list[Unit], list[tuple[str, str, str]]]:
        """Units (the map, then scene blocks of every split) and (split, source, reason) for unusable sources."""
        units, problems = [], []
        map_fp = quick_fingerprint(self.map_path) if self.map_path.is_file() else "missing"
        if map_fp == "missing":  # allowed (the constructor refuses it otherwise): said once, recorded
            log.warning("no semantic map at %s: converting with empty map polylines", self.map_path)
            problems.append((MAP_SPLIT, str(self.map_path), f"{self.map_path}: no semantic map "
                             "(dataset.allow_missing_map=true: converted with empty map polylines)"))
        units.append(Unit(f"map-{MAP_ID}", MAP_SPLIT, str(self.map_path), map_fp, (MAP_ID,)))
        for split in self.cfg["splits"]:
            path = self.root / "scenes" / f"{split}.zarr"
            try:
                blocks = LyftZarr.open(path).blocks()
            except ValueError as err:
                problems.append((split, str(path), str(err)))
                continue
            fp = quick_fingerprint(path)
            for k, (a, b) in enumerate(blocks):
                units.append(Unit(f"{split}-b{k:05d}", split, str(path), f"{fp}:{map_fp}", (a, b)))
        return units, problems

    def _lyft_map(self) -> LyftMap:
        return _load_map(str(self.map_path), str(self.cfg["meta_path"]), self.features["lane_points"],
                         self.features["crosswalk_points"])

    def load_map(self, map_id: str) -> MapRecord:
        """Lyft has one map for every scene."""
        return self._lyft_map().record

    def read_unit(self, unit: Unit) -> tuple[list[SceneRecord], list[tuple[str, str]]]:
        lyft_map = self._lyft_map()
        store = LyftZarr.open(Path(unit.source))
        return read_block(store, unit.params, lyft_map, unit.split, self.cfg["label_threshold"],
                          min_scene_frames(self.features))

    def sources(self, split: str) -> list[Path]:
        """The release files a split's shards come from (the maps 'split': map and meta.json)."""
        paths = ([self.map_path, Path(self.cfg["meta_path"])] if split == MAP_SPLIT
                 else [self.root / "scenes" / f"{split}.zarr"])
        return [p for p in paths if p.exists()]


@lru_cache(maxsize=2)
def _load_map(map_path: str, meta_path: str, lane_points: int, crosswalk_points: int) -> LyftMap:
    """Parsed once per process: the real semantic map takes seconds to decode."""
    if not Path(map_path).is_file():  # allowed: the plan has said so and recorded it
        return LyftMap(MapRecord.empty(MAP_ID, lane_points, crosswalk_points), {}, {}, {})
    return read_semantic_map(Path(map_path), read_world_to_ecef(Path(meta_path)), lane_points,
                             crosswalk_points, MAP_ID)

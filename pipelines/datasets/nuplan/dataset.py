"""nuPlan as a preprocessing dataset: one unit per log .db, one per map the logs use."""

from __future__ import annotations

import logging
import sqlite3
from functools import lru_cache
from pathlib import Path

from core.errors import InputError
from core.scene import MapRecord, SceneRecord, min_scene_frames
from pipelines.datasets.adapter import MAP_SPLIT, Unit, quick_fingerprint
from pipelines.datasets.nuplan.map_reader import read_map, resolve_map
from pipelines.datasets.nuplan.reader import read_log

log = logging.getLogger(__name__)


def log_map_name(path: Path) -> str:
    """``log.map_version`` (the map name) without copying the log: planning must stay cheap."""
    try:
        with path.open("rb") as fh:
            if fh.read(16) != b"SQLite format 3\x00":
                raise ValueError(f"{path}: not a SQLite database")
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        try:
            rows = conn.execute("SELECT map_version FROM log").fetchall()
        finally:
            conn.close()
    except sqlite3.DatabaseError as err:
        raise ValueError(f"{path}: cannot read the log table ({err})") from None
    if len(rows) != 1 or not rows[0][0]:
        raise ValueError(f"{path}: expected one log row with a map_version, found {len(rows)} rows")
    return str(rows[0][0])


class NuplanDataset:
    """The nuPlan readers as a ``DatasetAdapter`` of the generic preprocessing driver."""

    name = "nuplan"

    def __init__(self, cfg: dict, features: dict):
        self.cfg, self.features = cfg, features
        self.root = Path(cfg["root"])
        self.maps_root = Path(cfg["maps_root"])

    def split_dir(self, split: str) -> Path:
        return self.root / "nuplan-v1.1" / "splits" / split

    def plan(self) -> tuple[list[Unit], list[tuple[str, str, str]]]:
        """Map units for every map the logs use, then one unit per log; (split, source, reason) problems."""
        log_units, problems, maps = [], [], {}
        for split in self.cfg["splits"]:
            folder = self.split_dir(split)
            logs = sorted(folder.glob("*.db"))
            if not logs:
                problems.append((split, str(folder), f"{folder}: no .db logs found"))
            for path in logs:
                try:
                    map_name = log_map_name(path)
                except ValueError as err:
                    problems.append((split, str(path), str(err)))
                    continue
                if map_name not in maps:
                    maps[map_name] = self._map_path(map_name, problems)
                log_units.append(Unit(f"{split}-{path.stem}", split, str(path), quick_fingerprint(path),
                                      (map_name,)))
        map_units = [Unit(f"map-{name}", MAP_SPLIT, str(p or ""), quick_fingerprint(p) if p else "missing",
                          (name,)) for name, p in sorted(maps.items())]
        return map_units + log_units, problems

    def _map_path(self, map_name: str, problems: list[tuple[str, str, str]]) -> Path | None:
        """The map's file; None (a warning and a record in ``problems``) when it is missing and allowed."""
        try:
            return resolve_map(self.maps_root, map_name)
        except ValueError as err:
            reason = (f"maps root {self.maps_root} does not exist (dataset.maps_root)"
                      if not self.maps_root.is_dir() else str(err))
            if not self.cfg.get("allow_missing_map", False):
                raise InputError(f"missing map: {reason} (set dataset.allow_missing_map=true to convert "
                                 "without map polylines)") from None
            log.warning("%s: converting map '%s' with empty map polylines", reason, map_name)
            problems.append((MAP_SPLIT, map_name, f"{reason}: map '{map_name}' converted with empty map polylines "
                             "(dataset.allow_missing_map=true)"))
            return None

    def load_map(self, map_id: str) -> MapRecord:
        return _load_map(str(self.maps_root), map_id, self.features["lane_points"],
                         self.features["crosswalk_points"], bool(self.cfg.get("allow_missing_map", False)))

    def read_unit(self, unit: Unit) -> tuple[list[SceneRecord], list[tuple[str, str]]]:
        records, skipped, _ = read_log(Path(unit.source), unit.split, self.features["frame_rate_hz"],
                                       min_scene_frames(self.features))
        return records, skipped

    def sources(self, split: str) -> list[Path]:
        if split == MAP_SPLIT:
            return sorted(p for p in self.maps_root.glob("*/*/map.gpkg"))
        return sorted(self.split_dir(split).glob("*.db"))


@lru_cache(maxsize=4)
def _load_map(maps_root: str, map_name: str, lane_points: int, crosswalk_points: int,
              allow_missing: bool) -> MapRecord:
    """Read once per process and map: a real nuPlan map is hundreds of MB of GeoPackage."""
    try:
        path = resolve_map(Path(maps_root), map_name)
    except ValueError:
        if not allow_missing:
            raise
        return MapRecord.empty(map_name, lane_points, crosswalk_points)
    return read_map(path, lane_points, crosswalk_points, map_name)

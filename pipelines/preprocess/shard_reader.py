"""Stream shards back: maps once per dataset, then scenes part file by part file as ``SceneArrays``.

Part files of the four scene tables share their name (one unit each), so a part is read as four small
Parquet files and split into scenes by their (sorted) scene ids: memory stays bounded by one unit.
The parts read are those the split's ``manifest.json`` lists (``part_names``), never whatever else lies in
the folders: every reader of the shards goes through it.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from core.errors import InputError
from core.scene import MapArrays, SceneArrays
from pipelines.features import index_scene
from pipelines.lane_graph import link_edges
from pipelines.preprocess.shards import MAP_TABLES, SCENE_TABLES, SCHEMA_VERSION, SCHEMAS


def _points(column, width: int) -> np.ndarray:
    flat = column.combine_chunks().flatten().to_numpy(zero_copy_only=False)
    return flat.reshape(-1, width // 2, 2) if len(flat) else np.zeros((0, width // 2, 2))


def _geometries(column) -> np.ndarray:
    """A WKB column as an object array of shapely geometries (None where null)."""
    out = np.empty(len(column), object)
    values = column.to_pylist()
    present = [i for i, v in enumerate(values) if v is not None]
    if present:
        out[present] = shapely.from_wkb([values[i] for i in present])
    return out


def read_checked(split_dir: Path, table: str, name: str, digests: dict[str, dict]) -> pa.Table:
    """One part file, checked: its size and sha256 against the manifest's ``digests`` (where it records them) and
    every page's CRC32 as Parquet reads it. Parquet alone reads a part with 200 bytes overwritten as data (values
    like 3e107), and a truncated one fails with a bare ArrowInvalid: either is one InputError naming the file."""
    path = Path(split_dir) / table / name
    fix = "rerun `make preprocess`, which converts it again"
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"{path}: cannot read the part ({err.strerror or err}); {fix}") from None
    expected = digests.get(f"{table}/{name}")
    if expected is not None and len(data) != expected["size"]:
        raise InputError(f"{path}: {len(data)} bytes where the manifest records {expected['size']} (truncated or "
                         f"replaced); {fix}")
    if expected is not None and hashlib.sha256(data).hexdigest() != expected["sha256"]:
        raise InputError(f"{path}: its sha256 is not the manifest's (the file changed after conversion); {fix}")
    try:
        return pq.read_table(pa.BufferReader(data), page_checksum_verification=True)
    except (pa.ArrowException, OSError) as err:
        reason = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
        raise InputError(f"{path}: not a readable Parquet part ({type(err).__name__}: {reason}); {fix}") from None


def load_maps(dataset_dir: Path, lane_points: int, crosswalk_points: int) -> dict[str, MapArrays]:
    """Every map of a converted dataset (``<dataset_dir>/maps``, the parts its manifest lists), keyed by map id."""
    maps_dir = Path(dataset_dir) / "maps"
    names = part_names(maps_dir, MAP_TABLES)
    digests = read_manifest(maps_dir).get("digests", {})
    lanes, crosswalks, intersections = (
        pa.concat_tables([SCHEMAS[t].empty_table()] + [read_checked(maps_dir, t, n, digests) for n in names])
        for t in MAP_TABLES)
    out = {}
    lane_maps = lanes.column("map_id").to_numpy(zero_copy_only=False)
    cw_maps = crosswalks.column("map_id").to_numpy(zero_copy_only=False)
    area_maps = intersections.column("map_id").to_numpy(zero_copy_only=False)
    for map_id in sorted(set(lane_maps) | set(cw_maps) | set(area_maps)):
        sel = np.flatnonzero(lane_maps == map_id)
        part = lanes.take(sel)
        geometry = np.concatenate([_points(part.column(c), 2 * lane_points)
                                   for c in ("center_xy", "left_xy", "right_xy")], axis=-1)
        ids = part.column("lane_id").to_pylist()
        index = {lane: i for i, lane in enumerate(ids)}
        cw = crosswalks.take(np.flatnonzero(cw_maps == map_id))
        links = link_edges(index, *(part.column(c).to_pylist()
                                    for c in ("successor_ids", "predecessor_ids", "left_id", "right_id")))
        areas = intersections.take(np.flatnonzero(area_maps == map_id))
        out[map_id] = MapArrays(
            geometry, part.column("has_light").to_numpy(zero_copy_only=False).astype(bool), index,
            _points(cw.column("points_xy"), 2 * crosswalk_points), links,
            lane_speed_limit=part.column("speed_limit_mps").to_numpy(zero_copy_only=False).astype(np.float64),
            lane_polygons=_geometries(part.column("polygon_wkb")),
            lane_roadblock=np.array(part.column("roadblock_id").to_pylist(), dtype=object).reshape(-1),
            intersections=_geometries(areas.column("polygon_wkb")),
            intersection_ids=tuple(areas.column("intersection_id").to_pylist()))
    return out


_PART_NAME = re.compile(r"part-[^/\\\x00]+\.parquet")


def read_manifest(split_dir: Path) -> dict:
    """A split's ``manifest.json`` (docs/shards.md); a missing, unreadable, old or lost one is an InputError."""
    path = Path(split_dir) / "manifest.json"
    if not path.is_file():
        raise InputError(f"no shards at {split_dir}: no manifest.json (run `make preprocess` first)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: unreadable manifest ({type(err).__name__}: {err})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("parts"), list):
        raise InputError(f"{path}: the manifest lists no part files (written before they were listed): rerun "
                         "`make preprocess`, which resumes and rewrites the manifests")
    version = manifest.get("schema_version", SCHEMA_VERSION)  # hand-made manifests (tests) may leave it out
    if version != SCHEMA_VERSION:
        raise InputError(f"{path}: shards of schema {version}, this code reads schema {SCHEMA_VERSION} "
                         "(docs/shards.md): rerun `make preprocess`, which converts them again")
    if manifest.get("lost"):
        raise InputError(f"{split_dir}: preprocessing lost this split ({manifest['lost']}); fix the source "
                         "and rerun `make preprocess`")
    return manifest


def part_names(split_dir: Path, tables: Sequence[str] = SCENE_TABLES) -> list[str]:
    """The part files the split's manifest lists, each checked present in every one of ``tables``: the one list
    of parts every reader uses (a part on disk the manifest does not list is not read)."""
    split_dir = Path(split_dir)
    names = [str(n) for n in read_manifest(split_dir)["parts"]]
    for name in names:
        if not _PART_NAME.fullmatch(name):
            raise InputError(f"{split_dir / 'manifest.json'}: {name!r} is not a part file name")
        for table in tables:
            if not (split_dir / table / name).is_file():
                raise InputError(f"{split_dir / table / name}: listed in {split_dir / 'manifest.json'} but "
                                 "missing (rerun `make preprocess`)")
    return names


def read_part(split_dir: Path, name: str, maps: dict[str, MapArrays],
              margin_m: float = 80.0) -> Iterator[tuple[str, str, SceneArrays]]:
    """(scene id, map id, scene) for the scenes of one part file, indexed for sample building."""
    digests = read_manifest(split_dir).get("digests", {})
    tables = {t: read_checked(split_dir, t, name, digests) for t in SCENE_TABLES}
    scenes = tables["scenes"].to_pydict()
    cols = {t: {c: tables[t].column(c).to_numpy(zero_copy_only=False) for c in tables[t].column_names}
            for t in SCENE_TABLES if t != "scenes"}
    bounds = {t: _scene_bounds(cols[t]["scene_id"]) for t in cols}
    for i, scene_id in enumerate(scenes["scene_id"]):
        m = maps[scenes["map_id"][i]]
        f = _slice(cols["frames"], bounds["frames"].get(scene_id))
        a = _slice(cols["agents"], bounds["agents"].get(scene_id))
        lt = _slice(cols["traffic_lights"], bounds["traffic_lights"].get(scene_id))
        st = _slice(cols["static_objects"], bounds["static_objects"].get(scene_id))
        light_lane = np.array([m.lane_index.get(x, -1) for x in lt["lane_id"]], np.int64)
        keep = light_lane >= 0
        scene = index_scene(
            ego_xy=np.column_stack([f["ego_x"], f["ego_y"]]), ego_yaw=f["ego_yaw"],
            timestamp_ns=f["timestamp_ns"], goal=(scenes["goal_x"][i], scenes["goal_y"][i]),
            agent_frame=a["frame_index"], agent_track=a["track_id"], agent_xy=np.column_stack([a["x"], a["y"]]),
            agent_yaw=a["yaw"], agent_velocity=np.column_stack([a["vx"], a["vy"]]),
            agent_category=a["category"], agent_extent=np.column_stack([a["length"], a["width"]]),
            light_frame=lt["frame_index"][keep], light_lane_index=light_lane[keep],
            light_state=lt["state"][keep], lane_geometry=m.lane_geometry, lane_has_light=m.lane_has_light,
            crosswalks=m.crosswalks, margin_m=margin_m, lane_links=m.lane_links)
        yield scene_id, scenes["map_id"][i], replace(
            scene, static_frame=st["frame_index"], static_track=st["track_id"],
            static_xy=np.column_stack([st["x"], st["y"]]), static_yaw=st["yaw"],
            static_extent=np.column_stack([st["length"], st["width"]]), static_category=st["category"],
            route_roadblocks=tuple(scenes["route_roadblock_ids"][i] or ()))


def _scene_bounds(scene_ids: np.ndarray) -> dict[str, tuple[int, int]]:
    """Row range of every scene in a table whose rows are grouped by scene."""
    if len(scene_ids) == 0:
        return {}
    change = np.flatnonzero(scene_ids[1:] != scene_ids[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(scene_ids)]])
    return {scene_ids[s]: (int(s), int(e)) for s, e in zip(starts, ends, strict=True)}


def _slice(columns: dict[str, np.ndarray], bounds: tuple[int, int] | None) -> dict[str, np.ndarray]:
    s, e = bounds if bounds is not None else (0, 0)
    return {c: v[s:e] for c, v in columns.items()}

def in_logs(scene_id: str, logs: Sequence[str]) -> bool:
    """Whether a scene (id ``<log name>/<scene>``, docs/shards.md) belongs to one of the logs."""
    return scene_id.split("/", 1)[0] in logs

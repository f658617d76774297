"""The Parquet shard tables: their schemas, how scene and map records become them, and atomic writes.

Layout under ``<out_dir>/<dataset>/``:
``<split>/{scenes,frames,agents,traffic_lights,static_objects}/part-<unit>.parquet`` and
``maps/{lanes,crosswalks,intersections}/part-<map_id>.parquet``. A frame's content is stored once (no causal-window
copies), map geometry once per map; features are built when a sample is loaded. See docs/shards.md.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from core.atomic import atomic_path
from core.scene import MapRecord, SceneRecord
from pipelines.lane_graph import record_links

# 2: the lane graph in maps/lanes; 3: what nuPlan's metrics need (static objects, scene routes, lane speed limits,
# polygons and roadblocks, intersections). Older shards convert again (the config hash holds it) and readers refuse
# them in one line (shard_reader.read_manifest).
SCHEMA_VERSION = 3
ROW_GROUP_ROWS = 64_000  # ~1-3 MB groups: big enough for zstd, small enough to stream
SCENE_TABLES = ("scenes", "frames", "agents", "traffic_lights", "static_objects")
MAP_TABLES = ("lanes", "crosswalks", "intersections")

SCHEMAS = {
    "scenes": pa.schema([
        ("scene_id", pa.string()), ("map_id", pa.string()), ("source", pa.string()),
        ("num_frames", pa.int32()), ("goal_x", pa.float64()), ("goal_y", pa.float64()),
        ("route_roadblock_ids", pa.list_(pa.string())),  # null: the dataset has no routes (Lyft)
    ]),
    "frames": pa.schema([
        ("scene_id", pa.string()), ("frame_index", pa.int32()), ("timestamp_ns", pa.int64()),
        ("ego_x", pa.float64()), ("ego_y", pa.float64()), ("ego_yaw", pa.float64()),
    ]),
    "agents": pa.schema([
        ("scene_id", pa.string()), ("frame_index", pa.int32()), ("track_id", pa.int64()),
        ("x", pa.float64()), ("y", pa.float64()), ("yaw", pa.float32()),
        ("vx", pa.float32()), ("vy", pa.float32()), ("length", pa.float32()), ("width", pa.float32()),
        ("category", pa.int8()),
    ]),
    "traffic_lights": pa.schema([
        ("scene_id", pa.string()), ("frame_index", pa.int32()), ("lane_id", pa.string()),
        ("state", pa.int8()),
    ]),
    "static_objects": pa.schema([
        ("scene_id", pa.string()), ("frame_index", pa.int32()), ("track_id", pa.int64()),
        ("x", pa.float64()), ("y", pa.float64()), ("yaw", pa.float32()),
        ("length", pa.float32()), ("width", pa.float32()), ("category", pa.int8()),
    ]),
    "lanes": pa.schema([
        ("map_id", pa.string()), ("lane_id", pa.string()), ("has_light", pa.bool_()),
        ("center_xy", pa.list_(pa.float64())), ("left_xy", pa.list_(pa.float64())),
        ("right_xy", pa.list_(pa.float64())),
        ("successor_ids", pa.list_(pa.string())), ("predecessor_ids", pa.list_(pa.string())),
        ("left_id", pa.string()), ("right_id", pa.string()),
        ("speed_limit_mps", pa.float64()),  # NaN: none known
        ("polygon_wkb", pa.binary()),  # the release's polygon, WKB (null: none)
        ("roadblock_id", pa.string()),  # null: none
    ]),
    "crosswalks": pa.schema([
        ("map_id", pa.string()), ("crosswalk_id", pa.string()), ("points_xy", pa.list_(pa.float64())),
    ]),
    "intersections": pa.schema([
        ("map_id", pa.string()), ("intersection_id", pa.string()), ("polygon_wkb", pa.binary()),
    ]),
}


def _flat_lists(points: np.ndarray) -> pa.Array:
    """(N, P, 2) -> list<double> of x0, y0, x1, y1, ... per row (readable by any Parquet tool)."""
    n, width = len(points), int(np.prod(points.shape[1:]))
    offsets = np.arange(n + 1, dtype=np.int32) * width
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(np.asarray(points, np.float64).reshape(-1)))


def goal_point(record: SceneRecord, map_record: MapRecord) -> np.ndarray:
    """The scene's goal: its last ego position snapped to the nearest lane centre-line point."""
    last = record.ego_xy[-1]
    if len(map_record.lane_center) == 0:
        return last
    pts = map_record.lane_center.reshape(-1, 2)
    return pts[np.argmin(np.sum((pts - last) ** 2, axis=1))]


def _wkb(geometries: np.ndarray, n: int) -> pa.Array:
    """Geometries (None where there is none; an empty array: none at all) as a binary column of ISO WKB."""
    values = [None] * n if len(geometries) == 0 else [
        None if g is None or shapely.is_empty(g) else shapely.to_wkb(g, output_dimension=2) for g in geometries]
    return pa.array(values, pa.binary())


def _per_lane(values: np.ndarray, n: int, fill: object) -> list:
    """A per-lane attribute of a record, ``fill`` for every lane where the record has none."""
    return [fill] * n if len(values) == 0 else list(values)


def scene_tables(records: list[SceneRecord], map_record: MapRecord) -> dict[str, pa.Table]:
    """The per-split tables for a list of scenes (rows in scene, then frame order)."""
    cols: dict[str, dict[str, list[np.ndarray]]] = {t: {f.name: [] for f in SCHEMAS[t]} for t in SCENE_TABLES}
    routes = []
    for r in records:
        goal = goal_point(r, map_record)
        routes.append(None if r.route_roadblocks is None else list(r.route_roadblocks))
        _extend(cols["scenes"], scene_id=[r.scene_id], map_id=[r.map_id], source=[r.source],
                num_frames=[r.num_frames], goal_x=[goal[0]], goal_y=[goal[1]])
        _extend(cols["frames"], scene_id=np.full(r.num_frames, r.scene_id, object),
                frame_index=np.arange(r.num_frames), timestamp_ns=r.timestamp_ns,
                ego_x=r.ego_xy[:, 0], ego_y=r.ego_xy[:, 1], ego_yaw=r.ego_yaw)
        _extend(cols["agents"], scene_id=np.full(len(r.agent_frame), r.scene_id, object),
                frame_index=r.agent_frame, track_id=r.agent_track, x=r.agent_xy[:, 0], y=r.agent_xy[:, 1],
                yaw=r.agent_yaw, vx=r.agent_velocity[:, 0], vy=r.agent_velocity[:, 1],
                length=r.agent_extent[:, 0], width=r.agent_extent[:, 1], category=r.agent_category)
        _extend(cols["traffic_lights"], scene_id=np.full(len(r.light_frame), r.scene_id, object),
                frame_index=r.light_frame, lane_id=r.light_lane, state=r.light_state)
        _extend(cols["static_objects"], scene_id=np.full(len(r.static_frame), r.scene_id, object),
                frame_index=r.static_frame, track_id=r.static_track, x=r.static_xy[:, 0], y=r.static_xy[:, 1],
                yaw=r.static_yaw, length=r.static_extent[:, 0], width=r.static_extent[:, 1],
                category=r.static_category)
    cols["scenes"]["route_roadblock_ids"] = routes
    return {t: _table(t, c) for t, c in cols.items()}


def map_tables(record: MapRecord) -> dict[str, pa.Table]:
    n, m, k = len(record.lane_id), len(record.crosswalk_id), len(record.intersection_id)
    successors, predecessors, left, right = record_links(record)
    lanes = pa.Table.from_arrays([
        pa.array([record.map_id] * n, pa.string()), pa.array(record.lane_id, pa.string()),
        pa.array(record.lane_has_light.tolist(), pa.bool_()), _flat_lists(record.lane_center),
        _flat_lists(record.lane_left), _flat_lists(record.lane_right),
        pa.array(successors, pa.list_(pa.string())), pa.array(predecessors, pa.list_(pa.string())),
        pa.array(left, pa.string()), pa.array(right, pa.string()),
        pa.array(_per_lane(record.lane_speed_limit, n, np.nan), pa.float64()),
        _wkb(record.lane_polygon, n),
        pa.array(_per_lane(record.lane_roadblock, n, None), pa.string()),
    ], schema=SCHEMAS["lanes"])
    crosswalks = pa.Table.from_arrays([
        pa.array([record.map_id] * m, pa.string()), pa.array(record.crosswalk_id, pa.string()),
        _flat_lists(record.crosswalk_points),
    ], schema=SCHEMAS["crosswalks"])
    intersections = pa.Table.from_arrays([
        pa.array([record.map_id] * k, pa.string()), pa.array(record.intersection_id, pa.string()),
        _wkb(record.intersection_polygon, k),
    ], schema=SCHEMAS["intersections"])
    return {"lanes": lanes, "crosswalks": crosswalks, "intersections": intersections}


def _extend(columns: dict[str, list], **values) -> None:
    for name, value in values.items():
        columns[name].append(np.asarray(value))


def _table(name: str, columns: dict[str, list[np.ndarray]]) -> pa.Table:
    schema = SCHEMAS[name]
    arrays = []
    for f in schema:
        parts = columns[f.name]
        if pa.types.is_list(f.type):  # one Python list (or None) per row
            arrays.append(pa.array(parts, type=f.type))
            continue
        data = np.concatenate(parts) if parts else np.zeros(0)
        arrays.append(pa.array(data, type=f.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def write_parquet(table: pa.Table, path: Path) -> None:
    """Write under a temporary name in the same folder, then rename: no partial file ever looks finished."""
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", compression_level=9, row_group_size=ROW_GROUP_ROWS,
                       use_dictionary=["scene_id", "map_id", "source", "lane_id"], write_statistics=True,
                       write_page_checksum=True)  # CRC32 per page: readers verify it (shard_reader)

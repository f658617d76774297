"""Stream shards back: maps once per dataset, then scenes part file by part file as ``SceneArrays``.

Part files of the four scene tables share their name (one unit each), so a part is read as four small
Parquet files and split into scenes by their (sorted) scene ids: memory stays bounded by one unit.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipelines.features import index_scene
from pipelines.scene import MapArrays, SceneArrays


def _points(column, width: int) -> np.ndarray:
    flat = column.combine_chunks().flatten().to_numpy(zero_copy_only=False)
    return flat.reshape(-1, width // 2, 2) if len(flat) else np.zeros((0, width // 2, 2))


def load_maps(dataset_dir: Path, lane_points: int, crosswalk_points: int) -> dict[str, MapArrays]:
    """Every map of a converted dataset (``<dataset_dir>/maps``), keyed by map id."""
    lanes = pq.read_table(dataset_dir / "maps" / "lanes")
    crosswalks = pq.read_table(dataset_dir / "maps" / "crosswalks")
    out = {}
    lane_maps = lanes.column("map_id").to_numpy(zero_copy_only=False)
    cw_maps = crosswalks.column("map_id").to_numpy(zero_copy_only=False)
    for map_id in sorted(set(lane_maps) | set(cw_maps)):
        sel = np.flatnonzero(lane_maps == map_id)
        part = lanes.take(sel)
        geometry = np.concatenate([_points(part.column(c), 2 * lane_points)
                                   for c in ("center_xy", "left_xy", "right_xy")], axis=-1)
        ids = part.column("lane_id").to_pylist()
        cw = crosswalks.take(np.flatnonzero(cw_maps == map_id))
        out[map_id] = MapArrays(geometry, part.column("has_light").to_numpy(zero_copy_only=False).astype(bool),
                                {lane: i for i, lane in enumerate(ids)},
                                _points(cw.column("points_xy"), 2 * crosswalk_points))
    return out


def part_names(split_dir: Path) -> list[str]:
    return sorted(p.name for p in (split_dir / "frames").glob("part-*.parquet"))


def read_part(split_dir: Path, name: str, maps: dict[str, MapArrays],
              margin_m: float = 80.0) -> Iterator[tuple[str, str, SceneArrays]]:
    """(scene id, map id, scene) for the scenes of one part file, indexed for sample building."""
    tables = {t: pq.read_table(split_dir / t / name) for t in ("scenes", "frames", "agents", "traffic_lights")}
    scenes = tables["scenes"].to_pydict()
    cols = {t: {c: tables[t].column(c).to_numpy(zero_copy_only=False) for c in tables[t].column_names}
            for t in ("frames", "agents", "traffic_lights")}
    bounds = {t: _scene_bounds(cols[t]["scene_id"]) for t in cols}
    for i, scene_id in enumerate(scenes["scene_id"]):
        m = maps[scenes["map_id"][i]]
        f = _slice(cols["frames"], bounds["frames"].get(scene_id))
        a = _slice(cols["agents"], bounds["agents"].get(scene_id))
        lt = _slice(cols["traffic_lights"], bounds["traffic_lights"].get(scene_id))
        light_lane = np.array([m.lane_index.get(x, -1) for x in lt["lane_id"]], np.int64)
        keep = light_lane >= 0
        yield scene_id, scenes["map_id"][i], index_scene(
            ego_xy=np.column_stack([f["ego_x"], f["ego_y"]]), ego_yaw=f["ego_yaw"],
            timestamp_ns=f["timestamp_ns"], goal=(scenes["goal_x"][i], scenes["goal_y"][i]),
            agent_frame=a["frame_index"], agent_track=a["track_id"], agent_xy=np.column_stack([a["x"], a["y"]]),
            agent_yaw=a["yaw"], agent_velocity=np.column_stack([a["vx"], a["vy"]]),
            agent_category=a["category"], agent_extent=np.column_stack([a["length"], a["width"]]),
            light_frame=lt["frame_index"][keep], light_lane_index=light_lane[keep],
            light_state=lt["state"][keep], lane_geometry=m.lane_geometry, lane_has_light=m.lane_has_light,
            crosswalks=m.crosswalks, margin_m=margin_m)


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

"""Read one nuPlan log database into ``SceneRecord``s, resampled by timestamp to the configured rate.

A log is one SQLite file, opened read-only and copied into memory (the devkit's known speed-up); every table
is queried once per log and split into scenes with numpy, never per frame. ``lidar_pc`` is the clock.

Choices:
- frames: targets every ``1 / rate_hz`` from a scene's first lidar_pc up to its last; each takes the nearest
  lidar_pc strictly within half a period (so no lidar_pc serves two targets) and targets with none are
  dropped. ``timestamp_ns`` is the chosen lidar_pc's own stamp (not the target, not ``ego_pose.timestamp``).
  lidar_pc rows without an integer timestamp cannot be placed on the clock and are ignored.
- ego: ``ego_pose`` x, y of the REAR AXLE (nuPlan's convention, kept so planner outputs and the devkit's
  metrics share a frame; the box centre is ``schema.REAR_AXLE_TO_CENTER`` ahead) and yaw of the normalised
  quaternion.
- agents: ``lidar_box -> track -> category``; vehicle, bicycle and pedestrian become VEHICLE, CYCLIST and
  PEDESTRIAN; boxes with a non-finite x, y or yaw are dropped. Track ids are 0, 1, ... per scene in order of first
  appearance (by frame, then track rowid), unique within the scene. Extent is the box's own (length, width);
  velocity comes from finite differences of positions (as for Lyft), not the stored vx, vy.
- static objects: the boxes of the devkit's static categories (traffic_cone, barrier, czone_sign, generic_object:
  its ``STATIC_OBJECT_TYPES``) become the record's ``static_*`` rows (Category 3-6), read by the same rules as the
  agents (own track ids 0, 1, ... per scene); they are kept apart from the agents, so the model's inputs are the
  agents' alone. Other category names are dropped.
- route: ``scene.roadblock_ids``, the release's space-separated roadblock ids (the devkit's
  ``get_roadblock_ids_for_lidarpc_token_from_db`` splits it on " "), as a tuple of strings; NULL, empty or
  non-text is an empty route (the driver warns once per log).
- lights: ``traffic_light_status`` at the chosen lidar_pcs, lane ``connector_<lane_connector_id>`` (the
  map reader's id); green, yellow, red map to their LightState and anything else (unknown) to UNKNOWN; two
  rows for one connector in a frame keep the higher priority (red > yellow > green > unknown).
- scene ids ``<log file stem>/<scene.name>``; the token's hex replaces a name that is empty or not unique in
  the log. Scenes come in time order.
"""

from __future__ import annotations

import itertools
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from core.scene import STATIC_CATEGORIES, Category, LightState, SceneRecord, finite_difference_velocity
from pipelines.datasets.adapter import SceneError
from pipelines.datasets.nuplan.map_reader import connector_id

AGENT_CATEGORIES = {"vehicle": Category.VEHICLE, "bicycle": Category.CYCLIST,
                    "pedestrian": Category.PEDESTRIAN}
STATIC_OBJECT_CATEGORIES = {"traffic_cone": Category.TRAFFIC_CONE, "barrier": Category.BARRIER,
                            "czone_sign": Category.CZONE_SIGN, "generic_object": Category.GENERIC_OBJECT}
BOX_CATEGORIES = {**AGENT_CATEGORIES, **STATIC_OBJECT_CATEGORIES}  # every category name the reader keeps
STATIC_CODES = np.array(sorted(int(c) for c in STATIC_CATEGORIES))
LIGHT_STATES = {"green": LightState.GREEN, "yellow": LightState.YELLOW, "red": LightState.RED,
                "unknown": LightState.UNKNOWN}
USED_COLUMNS: dict[str, tuple[str, ...]] = {  # every table and column the reader touches, checked up front
    "log": ("map_version",),
    "scene": ("token", "name"),  # and roadblock_ids where present (a log without the column has no routes)
    "lidar_pc": ("token", "ego_pose_token", "scene_token", "timestamp"),
    "ego_pose": ("token", "x", "y", "qw", "qx", "qy", "qz"),
    "lidar_box": ("lidar_pc_token", "track_token", "x", "y", "yaw", "length", "width"),
    "track": ("token", "category_token"),
    "category": ("token", "name"),
    "traffic_light_status": ("lidar_pc_token", "lane_connector_id", "status"),
}
SQLITE_MAGIC = b"SQLite format 3\x00"


def open_log(path: Path) -> sqlite3.Connection:
    """An in-memory copy of a log opened read-only, checked to hold every table and column we read."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            magic = fh.read(len(SQLITE_MAGIC))
    except OSError as err:
        raise ValueError(f"{path}: cannot open the log database ({err.strerror})") from None
    if magic != SQLITE_MAGIC:
        raise ValueError(f"{path}: not a SQLite database")
    mem = sqlite3.connect(":memory:")
    try:
        src = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        try:
            src.backup(mem)
        finally:
            src.close()
        _check_schema(mem, path)
    except sqlite3.DatabaseError as err:
        mem.close()
        raise ValueError(f"{path}: unreadable SQLite database ({err})") from None
    except ValueError:
        mem.close()
        raise
    return mem


def _check_schema(conn: sqlite3.Connection, path: Path) -> None:
    problems = []
    for table, columns in USED_COLUMNS.items():
        present = {row[1] for row in conn.execute(f"PRAGMA table_info({table})")}
        if not present:
            problems.append(f"missing table {table}")
            continue
        missing = [c for c in columns if c not in present]
        if missing:
            problems.append(f"table {table} lacks column(s) {', '.join(missing)}")
    if problems:
        raise ValueError(f"{path}: {'; '.join(problems)}")


def _map_name(conn: sqlite3.Connection, path: Path) -> str:
    rows = conn.execute("SELECT map_version FROM log").fetchall()
    if len(rows) != 1:
        raise ValueError(f"{path}: expected one log row, found {len(rows)}")
    if not isinstance(rows[0][0], str) or not rows[0][0]:
        raise ValueError(f"{path}: log.map_version is empty")
    return rows[0][0]


def _real(column: str) -> str:
    """SQL reading a REAL column as a number, or NULL (NaN in numpy) for NULL and text such as 'nan'."""
    return f"CASE WHEN typeof({column}) IN ('real', 'integer') THEN {column} END"


def _array(conn: sqlite3.Connection, sql: str, columns: int, dtype: type, params: tuple = ()) -> np.ndarray:
    """A query's rows as one (n, columns) array: one fetch and one conversion per query, no row loop."""
    rows = conn.execute(sql, params).fetchall()
    values = itertools.chain.from_iterable(rows)
    return np.fromiter(values, dtype, count=len(rows) * columns).reshape(-1, columns)


def resample_by_time(timestamps_us: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices into sorted ``timestamps_us`` of the row nearest each target (targets without one dropped)."""
    t = (timestamps_us - timestamps_us[0]).astype(np.float64)
    period = 1e6 / rate_hz
    targets = period * np.arange(int(np.floor(t[-1] / period)) + 1)
    right = np.clip(np.searchsorted(t, targets), 1, len(t) - 1) if len(t) > 1 else np.zeros(len(targets), int)
    left = np.maximum(right - 1, 0)
    pick = np.where(np.abs(t[left] - targets) <= np.abs(t[right] - targets), left, right)
    return pick[np.abs(t[pick] - targets) < period / 2]


@dataclass
class _Scene:
    """A scene that passed its checks: its id and its chosen frames, in time order."""

    scene_id: str
    lidar_pc: np.ndarray  # (F,) lidar_pc rowid
    timestamp_us: np.ndarray  # (F,) int64
    xy: np.ndarray  # (F, 2)
    yaw: np.ndarray  # (F,)
    route: tuple[str, ...] = ()  # scene.roadblock_ids
    first: int = 0  # global index of its first frame over all kept scenes


def read_log(path: Path, split: str, rate_hz: float, min_frames: int
             ) -> tuple[list[SceneRecord], list[tuple[str, str]], str]:
    """Scene records of one log, (scene id, reason) for scenes skipped, and the log's map name.

    Raises ValueError naming the file for file-level problems (not SQLite, missing tables or columns, no
    single log row); per-scene problems become skip reasons. ``split`` is the release split the log is in;
    scene ids (log name / scene) are unique within it already, so it is not part of them.
    """
    path = Path(path)
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    conn = open_log(path)
    try:
        map_name = _map_name(conn, path)
        kept, skipped = _scenes(conn, path, rate_hz, min_frames)
        agents, lights = _agents_and_lights(conn, kept)
    finally:
        conn.close()
    records = [_record(scene, agents, lights, map_name, path) for scene in kept]
    return records, skipped, map_name


def _scene_ids(conn: sqlite3.Connection, path: Path) -> tuple[dict[int, str], dict[int, tuple[str, ...]]]:
    """scene rowid -> ``<log>/<name>`` (the token's hex where the name is empty or shared), and scene rowid ->
    its route (``roadblock_ids`` split on whitespace; () where NULL, empty or not text)."""
    has_route = "roadblock_ids" in {row[1] for row in conn.execute("PRAGMA table_info(scene)")}
    rows = conn.execute(f"SELECT rowid, token, name, {'roadblock_ids' if has_route else 'NULL'} FROM scene").fetchall()
    names = [name if isinstance(name, str) and name else None for _, _, name, _ in rows]
    counts = pd.Series(names, dtype=object).value_counts()
    ids = {rowid: f"{path.stem}/{name if name is not None and counts[name] == 1 else bytes(token).hex()}"
           for (rowid, token, _, _), name in zip(rows, names, strict=True)}
    return ids, {rowid: route_roadblocks(roadblocks) for rowid, _, _, roadblocks in rows}


def route_roadblocks(value: object) -> tuple[str, ...]:
    """A ``scene.roadblock_ids`` value as roadblock ids: the release separates them by single spaces."""
    return tuple(value.split()) if isinstance(value, str) else ()


def _scenes(conn: sqlite3.Connection, path: Path, rate_hz: float, min_frames: int
            ) -> tuple[list[_Scene], list[tuple[str, str]]]:
    """Resample every scene's lidar_pcs and check its poses; returns kept scenes and skip reasons."""
    scene_ids, routes = _scene_ids(conn, path)
    joins = ("FROM lidar_pc AS lp JOIN scene AS s ON s.token = lp.scene_token "
             "LEFT JOIN ego_pose AS e ON e.token = lp.ego_pose_token WHERE typeof(lp.timestamp) = 'integer'")
    clock = _array(conn, f"SELECT s.rowid, lp.rowid, lp.timestamp {joins}", 3, np.int64)
    pose = _array(conn, f"SELECT {', '.join(_real('e.' + c) for c in ('x', 'y', 'qw', 'qx', 'qy', 'qz'))} "
                  f"{joins}", 6, np.float64)
    order = np.lexsort((clock[:, 2], clock[:, 0]))
    clock, pose = clock[order], pose[order]
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero quaternion gives NaN: skipped below
        w, qx, qy, qz = (pose[:, 2:] / np.linalg.norm(pose[:, 2:], axis=1, keepdims=True)).T
    yaw = np.arctan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    candidates, skipped = [], []
    for rowid, scene_id in scene_ids.items():
        lo, hi = np.searchsorted(clock[:, 0], [rowid, rowid + 1])
        if lo == hi:
            skipped.append((scene_id, f"{path}: scene {scene_id} has no lidar_pc rows"))
            continue
        pick = lo + resample_by_time(clock[lo:hi, 2], rate_hz)
        scene = _Scene(scene_id, clock[pick, 1], clock[pick, 2], pose[pick, :2], yaw[pick], routes[rowid])
        try:
            _check_scene(scene, path, rate_hz, min_frames)
        except SceneError as err:
            skipped.append((scene_id, str(err)))
            continue
        candidates.append(scene)
    candidates.sort(key=lambda sc: int(sc.timestamp_us[0]))
    first = 0
    for scene in candidates:
        scene.first, first = first, first + len(scene.timestamp_us)
    return candidates, skipped


def _check_scene(scene: _Scene, path: Path, rate_hz: float, min_frames: int) -> None:
    frames = len(scene.timestamp_us)
    finite = np.isfinite(scene.xy).all(axis=1) & np.isfinite(scene.yaw)
    if not finite.all():
        raise SceneError(f"{path}: scene {scene.scene_id} has NaN, inf or missing ego poses "
                         f"({int((~finite).sum())} of {frames} frames)")
    if frames < min_frames:
        raise SceneError(f"{path}: scene {scene.scene_id} has {frames} frames at {rate_hz:g} Hz, fewer than "
                         f"history + future ({min_frames})")


def _agents_and_lights(conn: sqlite3.Connection, kept: list[_Scene]) -> tuple[np.ndarray, np.ndarray]:
    """Agent boxes and light states at the chosen lidar_pcs of the kept scenes, keyed by global frame.

    Returns (n, 8) [frame, track rowid, category, x, y, yaw, length, width] sorted by frame and track (agents and
    static objects alike: ``_record`` splits them by category), and
    (m, 3) int [frame, connector fid, LightState] sorted by frame and connector, one row per pair.
    """
    conn.execute("CREATE TEMP TABLE chosen (token BLOB PRIMARY KEY, frame INTEGER NOT NULL) WITHOUT ROWID")
    conn.executemany("INSERT INTO chosen SELECT token, ? FROM lidar_pc WHERE rowid = ?",
                     [(scene.first + i, int(pc)) for scene in kept for i, pc in enumerate(scene.lidar_pc)])
    conn.execute("CREATE TEMP TABLE agent_track (token BLOB PRIMARY KEY, id INTEGER NOT NULL, "
                 "category INTEGER NOT NULL) WITHOUT ROWID")
    case = " ".join(f"WHEN ? THEN {int(cat)}" for cat in BOX_CATEGORIES.values())
    conn.execute(f"INSERT INTO agent_track SELECT t.token, t.rowid, CASE cat.name {case} END FROM track AS t "
                 f"JOIN category AS cat ON cat.token = t.category_token WHERE cat.name IN "
                 f"({', '.join('?' * len(BOX_CATEGORIES))})", (*BOX_CATEGORIES, *BOX_CATEGORIES))
    boxes = _array(conn, f"SELECT c.frame, a.id, a.category, "
                   f"{', '.join(_real('b.' + c) for c in ('x', 'y', 'yaw', 'length', 'width'))} "
                   "FROM lidar_box AS b JOIN chosen AS c ON c.token = b.lidar_pc_token "
                   "JOIN agent_track AS a ON a.token = b.track_token", 8, np.float64)
    boxes = boxes[np.isfinite(boxes[:, 3:6]).all(axis=1)]
    boxes = boxes[np.lexsort((boxes[:, 1], boxes[:, 0]))]
    states = " ".join(f"WHEN ? THEN {int(state)}" for state in LIGHT_STATES.values())
    lights = _array(conn, f"SELECT c.frame, s.lane_connector_id, CASE s.status {states} ELSE "
                    f"{int(LightState.UNKNOWN)} END FROM traffic_light_status AS s JOIN chosen AS c "
                    "ON c.token = s.lidar_pc_token WHERE typeof(s.lane_connector_id) = 'integer'",
                    3, np.int64, tuple(LIGHT_STATES))
    lights = lights[np.lexsort((lights[:, 2], lights[:, 1], lights[:, 0]))]
    last = np.ones(len(lights), bool)  # the highest state of each (frame, connector) sorts last
    last[:-1] = (lights[1:, :2] != lights[:-1, :2]).any(axis=1)
    return boxes, lights[last]


def _record(scene: _Scene, boxes: np.ndarray, lights: np.ndarray, map_name: str, path: Path) -> SceneRecord:
    lo, hi = scene.first, scene.first + len(scene.timestamp_us)
    a0, a1 = np.searchsorted(boxes[:, 0], [lo, hi])
    static = np.isin(boxes[a0:a1, 2], STATIC_CODES)
    rows, statics = boxes[a0:a1][~static], boxes[a0:a1][static]
    frame = (rows[:, 0] - lo).astype(np.int32)
    track = pd.factorize(rows[:, 1])[0].astype(np.int64)  # 0, 1, ... in order of first appearance
    xy = rows[:, 3:5].copy()
    timestamp_ns = scene.timestamp_us * 1000
    l0, l1 = np.searchsorted(lights[:, 0], [lo, hi])
    light = lights[l0:l1]
    return SceneRecord(
        scene_id=scene.scene_id,
        map_id=map_name,
        source=str(path),
        timestamp_ns=timestamp_ns,
        ego_xy=scene.xy,
        ego_yaw=scene.yaw,
        agent_frame=frame,
        agent_track=track,
        agent_xy=xy,
        agent_yaw=rows[:, 5].astype(np.float32),
        agent_velocity=finite_difference_velocity(frame, track, xy, timestamp_ns),
        agent_extent=rows[:, 6:8].astype(np.float32),
        agent_category=rows[:, 2].astype(np.int8),
        light_frame=(light[:, 0] - lo).astype(np.int32),
        light_lane=np.array([connector_id(c) for c in light[:, 1].tolist()], dtype=object),
        light_state=light[:, 2].astype(np.int8),
        static_frame=(statics[:, 0] - lo).astype(np.int32),
        static_track=pd.factorize(statics[:, 1])[0].astype(np.int64),
        static_xy=statics[:, 3:5].copy(),
        static_yaw=statics[:, 5].astype(np.float32),
        static_extent=statics[:, 6:8].astype(np.float32),
        static_category=statics[:, 2].astype(np.int8),
        route_roadblocks=scene.route,
    )

"""Write a SimulatedCity as the logs of a nuPlan release: one SQLite log per host span (the maps come from
``nuplan_map_writer``).

A log's poses and boxes carry the offset of the map it is dealt to (round-robin over ``MAP_ORDER``; Singapore's
logs are the right-hand city at a Singapore UTM position). Everything is deterministic from the city: tokens are a
keyed bijective hash of the row index, jitter comes from seeded generators, and SQLite files are written by the same
statements in the same order. Logs are named by a start time that grows with the span index, so sorted log names
follow ``cut_spans`` order.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import sqlite3
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import shapely

from core.geometry import rotate_into_frames
from pipelines.datasets.nuplan.schema import (
    CATEGORIES,
    LIDAR_CHANNEL,
    LIDAR_HZ,
    MAPS,
    MIN_SCENES_PER_LOG,
    REAR_AXLE_TO_CENTER,
    SCENE_MAX_S,
    TABLES,
    MapSpec,
    create_table_sql,
)
from pipelines.sample.city import AgentKind, Lane, Signal, SimulatedCity, Tracks
from pipelines.sample.nuplan_map_writer import MAP_ORIGINS, MapIndex, nuplan_road_map, write_maps
from pipelines.sample.scenes import Span, cut_spans
from pipelines.sample.street_objects import WorkZone, box, work_zone

MAP_ORDER = ("us-nv-las-vegas-strip", "us-ma-boston", "us-pa-pittsburgh-hazelwood", "sg-one-north")
SPLITS = Path("nuplan-v1.1") / "splits"
SPLIT_NAME = "mini"  # the sample's logs: the release's mini split
PCS_PER_SCENE = round(SCENE_MAX_S * LIDAR_HZ)
LIDAR_PERIOD_US = round(1e6 / LIDAR_HZ)
LIDAR_JITTER_US = 300.0  # sd of the sweep-time jitter, clipped to +/- 3 sd
EGO_POSE_LAG_US = (200, 3000)  # ego_pose stamps precede their lidar_pc by this much, as in real logs
CAMERA_CHANNEL = "CAM_F0"
IMAGE_EVERY = 2  # one image per two sweeps: 10 Hz
IMAGE_DELAY_US = (2000, 20000)
BOX_RADIUS_M = 60.0
TRAFFIC_LIGHT_RADIUS_M = 100.0  # statuses are logged for signalised connectors near the ego
DIFF_STEP_S = 0.05  # central differences for yaw rate and accelerations
LANE_SEARCH_M = 4.0
HEADING_WEIGHT_M = 10.0  # lane matching cost: metres of offset per unit of (1 - cos heading error)
STATIONARY_MPS = 0.3
STARTING_TURN_S = 2.0
ROUTE_LOOKAHEAD_S = 20.0  # a scenario may start at a scene's last sweep and run 15 s past it
VEHICLES = ("veh-35", "veh-28", "veh-26", "veh-12", "veh-37", "veh-47", "veh-14", "veh-20")
CATEGORY_OF_KIND = {
    AgentKind.CAR: "vehicle",
    AgentKind.VAN: "vehicle",
    AgentKind.TRUCK: "vehicle",
    AgentKind.BUS: "vehicle",
    AgentKind.CYCLIST: "bicycle",
    AgentKind.PEDESTRIAN: "pedestrian",
    AgentKind.UNKNOWN: "generic_object",
}
STATUS_OF_SIGNAL = {Signal.GREEN: "green", Signal.YELLOW: "yellow", Signal.RED: "red"}
WORK_ZONE_EVERY = 2  # logs 0, 2, 4, ... pass a road-works site (cones, barriers, a czone sign) on their route
WORK_ZONE_CONFIDENCE = 0.9

Row = tuple
Tables = dict[str, list[Row]]


def write_nuplan(city: SimulatedCity, out_dir: Path, num_logs: int, scenes_per_log: int, split: str = SPLIT_NAME,
                 maps: bool = True) -> None:
    """Write ``num_logs`` logs of ``scenes_per_log`` 20 s scenes under ``out_dir``'s ``splits/<split>`` folder,
    plus the maps root unless ``maps`` is False (a benchmark split beside the sample reuses the sample's maps).

    Raises ValueError for no logs, fewer than 5 scenes per log (the devkit's scenario query then yields no
    scenario) or host drives too short for the requested logs.
    """
    if num_logs < 1:
        raise ValueError(f"num_logs must be at least 1, got {num_logs}")
    if scenes_per_log < MIN_SCENES_PER_LOG:
        raise ValueError(
            f"scenes_per_log must be at least {MIN_SCENES_PER_LOG} (devkit scenario query), "
            f"got {scenes_per_log}"
        )
    try:
        spans = cut_spans(city.hosts, num_logs, scenes_per_log * SCENE_MAX_S)
    except ValueError as err:
        raise ValueError(
            f"not enough simulated time for {num_logs} logs of {scenes_per_log} scenes: {err}"
        ) from err
    road_map = nuplan_road_map(city.road_map)
    index = MapIndex.build(road_map)
    if maps:
        write_maps(road_map, index, Path(out_dir) / "maps")
    split_dir = Path(out_dir) / SPLITS / split
    split_dir.mkdir(parents=True, exist_ok=True)
    for plan in _log_plans(city.seed, spans):
        _write_db(split_dir / f"{plan.name}.db", _log_tables(city, index, plan))



@dataclass(frozen=True)
class LogPlan:
    """Who, where and when one log is: its span, map, name and unix start time."""

    seed: int
    index: int
    span: Span
    spec: MapSpec
    name: str
    start: datetime

    @property
    def t0_us(self) -> int:
        """log.timestamp: the unix time of the span start, the zero of the log's own clock."""
        return round(self.start.timestamp() * 1e6)

    @property
    def origin(self) -> np.ndarray:
        return np.array(MAP_ORIGINS[self.spec.name])

    def rng(self, purpose: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.index, purpose, 0x6E75706C])


def _log_plans(seed: int, spans: list[Span]) -> list[LogPlan]:
    """Names like 2021.07.16.20.45.29_veh-35_01095_01486, an hour apart so names sort in span order."""
    rng = np.random.default_rng([seed, 0x6C6F67])
    day = datetime(2021, 5, 10, 8, tzinfo=UTC) + timedelta(days=int(rng.integers(0, 60)))
    plans = []
    for k, span in enumerate(spans):
        start = day + timedelta(hours=k, seconds=int(rng.integers(0, 3000)))
        vehicle = VEHICLES[span.host % len(VEHICLES)]
        name = f"{start:%Y.%m.%d.%H.%M.%S}_{vehicle}_{int(span.start_s):05d}_{round(span.end_s):05d}"
        plans.append(LogPlan(seed, k, span, MAPS[MAP_ORDER[k % len(MAP_ORDER)]], name, start))
    return plans


def _tokens(key: tuple, count: int) -> list[bytes]:
    """``count`` distinct 8-byte tokens: splitmix64 (a bijection) of a keyed counter."""
    base = int.from_bytes(hashlib.blake2b(repr(key).encode(), digest_size=8).digest(), "big")
    z = np.arange(count, dtype=np.uint64) + np.uint64(base)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    raw = (z ^ (z >> np.uint64(31))).astype(">u8").tobytes()
    return [raw[i : i + 8] for i in range(0, len(raw), 8)]


def _chain(tokens: list[bytes]) -> tuple[list[bytes | None], list[bytes | None]]:
    """next and prev tokens of a time-ordered chain, None at the ends."""
    return [*tokens[1:], None], [None, *tokens[:-1]]


@dataclass(frozen=True)
class Clock:
    """The log's sensor clock: jittered 20 Hz sweeps, ego poses just before them, images at 10 Hz."""

    t0_us: int
    start_s: float
    lidar_us: np.ndarray
    ego_us: np.ndarray
    image_sweeps: np.ndarray  # index of the sweep each image belongs to
    image_us: np.ndarray

    def sim_s(self, us: np.ndarray) -> np.ndarray:
        """Simulation seconds of log timestamps (exactly what the file states)."""
        return self.start_s + (np.asarray(us) - self.t0_us) * 1e-6


def _clock(plan: LogPlan, num_sweeps: int) -> Clock:
    rng = plan.rng(1)
    jitter = np.clip(rng.normal(0.0, LIDAR_JITTER_US, num_sweeps), -3 * LIDAR_JITTER_US, 3 * LIDAR_JITTER_US)
    lidar = plan.t0_us + np.rint((np.arange(num_sweeps) + 0.5) * LIDAR_PERIOD_US + jitter).astype(np.int64)
    ego = lidar - rng.integers(*EGO_POSE_LAG_US, num_sweeps)
    sweeps = np.arange(0, num_sweeps, IMAGE_EVERY)
    images = lidar[sweeps] + rng.integers(*IMAGE_DELAY_US, len(sweeps))
    return Clock(plan.t0_us, plan.span.start_s, lidar, ego, sweeps, images)


@dataclass(frozen=True)
class EgoMotion:
    """The host as the devkit sees the ego: rear axle pose, ego-frame velocity and acceleration, yaw rate."""

    xy: np.ndarray  # (M, 2) rear axle, city frame
    yaw: np.ndarray
    velocity: np.ndarray  # (M, 2) ego frame
    acceleration: np.ndarray  # (M, 2) ego frame
    yaw_rate: np.ndarray


def _unit(yaw: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)


def _neighbours(tracks: Tracks, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times a differentiation step before and after, kept inside the simulated span."""
    return (
        np.clip(times - DIFF_STEP_S, 0.0, tracks.duration),
        np.clip(times + DIFF_STEP_S, 0.0, tracks.duration),
    )


def _rear_axle(host: Tracks, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rear-axle position, yaw, global velocity and yaw rate of a one-agent track (rigid-body kinematics)."""
    before, after = _neighbours(host, times)
    pos, yaw, vel, _ = host.sample(times)
    pos, yaw, vel = pos[:, 0], yaw[:, 0], vel[:, 0]
    rate = (host.sample(after)[1][:, 0] - host.sample(before)[1][:, 0]) / (after - before)
    heading = _unit(yaw)
    left = np.stack([-heading[:, 1], heading[:, 0]], axis=-1)
    return pos - REAR_AXLE_TO_CENTER * heading, yaw, vel - REAR_AXLE_TO_CENTER * rate[:, None] * left, rate


def _ego_motion(tracks: Tracks, agent: int, times: np.ndarray) -> EgoMotion:
    keep = slice(agent, agent + 1)
    host = replace(
        tracks,
        position=tracks.position[:, keep],
        yaw=tracks.yaw[:, keep],
        velocity=tracks.velocity[:, keep],
        present=tracks.present[:, keep],
        kind=tracks.kind[keep],
        extent=tracks.extent[keep],
        parked=tracks.parked[keep],
        confidence=tracks.confidence[keep],
    )
    xy, yaw, velocity, rate = _rear_axle(host, times)
    before, after = _neighbours(host, times)
    acceleration = (_rear_axle(host, after)[2] - _rear_axle(host, before)[2]) / (after - before)[:, None]
    return EgoMotion(xy, yaw, rotate_into_frames(velocity, yaw), rotate_into_frames(acceleration, yaw), rate)


def _locate_lanes(lanes: tuple[Lane, ...], xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Index into ``lanes`` of the lane each pose drives on (-1 off the lanes): near and heading-aligned."""
    lines = np.array([shapely.LineString(lane.centerline) for lane in lanes])
    points = shapely.points(xy)
    point_i, lane_i = shapely.STRtree(lines).query(points, predicate="dwithin", distance=LANE_SEARCH_M)
    found = np.full(len(xy), -1)
    along = shapely.line_locate_point(lines[lane_i], points[point_i])
    length = shapely.length(lines[lane_i])
    a = shapely.get_coordinates(shapely.line_interpolate_point(lines[lane_i], np.maximum(along - 0.5, 0.0)))
    b = shapely.get_coordinates(
        shapely.line_interpolate_point(lines[lane_i], np.minimum(along + 0.5, length))
    )
    heading = np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0])
    cost = shapely.distance(points[point_i], lines[lane_i]) + HEADING_WEIGHT_M * (
        1 - np.cos(yaw[point_i] - heading)
    )
    order = np.lexsort((cost, point_i))
    first = np.ones(len(order), dtype=bool)
    first[1:] = point_i[order][1:] != point_i[order][:-1]
    found[point_i[order][first]] = lane_i[order][first]
    return found


def _route(index: MapIndex, lane_at: np.ndarray) -> str:
    """Space-separated roadblock ids (lane groups and lane group connectors) in driving order."""
    route: list[int] = []
    for i in lane_at[lane_at >= 0]:
        roadblock = index.group_of(index.lanes[i])
        if not route or route[-1] != roadblock:
            route.append(roadblock)
    return " ".join(map(str, route))


def _scenario_types(index: MapIndex, lane_at: np.ndarray, speed: np.ndarray) -> list[list[str]]:
    """Per sweep: stationary_in_traffic, on_intersection and the first seconds of a left or right turn."""
    types: list[list[str]] = [[] for _ in lane_at]
    entered = 0
    for i, lane_i in enumerate(lane_at):
        if i > 0 and lane_i != lane_at[i - 1]:
            entered = i
        lane = index.lanes[lane_i] if lane_i >= 0 else None
        if speed[i] < STATIONARY_MPS:
            types[i].append("stationary_in_traffic")
        if lane is not None and index.connector_intersection.get(lane.lane_id) is not None:
            types[i].append("on_intersection")
            if lane.turn in ("left", "right") and i - entered < STARTING_TURN_S * LIDAR_HZ:
                types[i].append(f"starting_{lane.turn}_turn")
    return types


@dataclass(frozen=True)
class Boxes:
    """Detections of the other agents near the ego: sweep index, agent index and state per box."""

    sweep: np.ndarray
    agent: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray


def _boxes(tracks: Tracks, host: int, times: np.ndarray, ego_xy: np.ndarray) -> Boxes:
    pos, yaw, vel, present = tracks.sample(times)
    near = np.linalg.norm(pos - ego_xy[:, None], axis=-1) <= BOX_RADIUS_M
    near[:, host] = False
    sweep, agent = np.nonzero(present & near)
    wrapped = np.angle(np.exp(1j * yaw[sweep, agent]))
    return Boxes(sweep, agent, pos[sweep, agent], wrapped, vel[sweep, agent])


def _log_tables(city: SimulatedCity, index: MapIndex, plan: LogPlan) -> Tables:
    """Every row of one log database."""
    num_sweeps = round((plan.span.end_s - plan.span.start_s) / SCENE_MAX_S) * PCS_PER_SCENE
    clock = _clock(plan, num_sweeps)
    key = (city.seed, plan.index)
    log_token = _tokens((*key, "log"), 1)[0]
    ego = _ego_motion(city.tracks, plan.span.agent_index, clock.sim_s(clock.ego_us))
    ego_tokens = _tokens((*key, "ego_pose"), num_sweeps)
    at_sweep = _ego_motion(city.tracks, plan.span.agent_index, clock.sim_s(clock.lidar_us))
    lidar_tokens = _tokens((*key, "lidar_pc"), num_sweeps)
    scene_tokens = _tokens((*key, "scene"), num_sweeps // PCS_PER_SCENE)
    lane_at = _locate_lanes(index.lanes, at_sweep.xy, at_sweep.yaw)
    tables: Tables = {
        "log": [
            (
                log_token,
                VEHICLES[plan.span.host % len(VEHICLES)],
                f"{plan.start:%Y-%m-%d}",
                plan.t0_us,
                plan.name,
                plan.spec.location,
                plan.spec.name,
            )
        ],
        "ego_pose": _ego_rows(ego, clock.ego_us, ego_tokens, plan, log_token),
        **_sensor_rows(plan, key, log_token, clock, lidar_tokens, ego_tokens, scene_tokens),
        "scene": _scene_rows(index, plan, key, log_token, scene_tokens, ego_tokens, lane_at),
        "scenario_tag": _tag_rows(
            key, lidar_tokens, _scenario_types(index, lane_at, np.linalg.norm(at_sweep.velocity, axis=1))
        ),
        "traffic_light_status": _traffic_light_rows(city, index, key, clock, lidar_tokens, at_sweep.xy),
    }
    tables.update(_object_rows(city, plan, key, clock, lidar_tokens, at_sweep.xy))
    if plan.index % WORK_ZONE_EVERY == 0:
        zone = work_zone(plan.rng(2), at_sweep.xy, _static_boxes(city.tracks))
        for table, rows in _work_zone_rows(zone, city, plan, key, lidar_tokens, at_sweep.xy).items():
            tables[table] = tables[table] + rows
    return {table: tables[table] for table in TABLES}


def _rows(*columns: list | np.ndarray) -> list[Row]:
    """Rows from columns; numpy columns become Python scalars, scalars repeat down the column."""
    n = max(len(c) for c in columns if isinstance(c, list | np.ndarray))
    lists = [
        c.tolist() if isinstance(c, np.ndarray) else c if isinstance(c, list) else [c] * n for c in columns
    ]
    return list(zip(*lists, strict=True))


def _ego_rows(
    ego: EgoMotion, stamps: np.ndarray, tokens: list[bytes], plan: LogPlan, log_token: bytes
) -> list[Row]:
    xy = ego.xy + plan.origin
    v, a = ego.velocity, ego.acceleration
    return _rows(
        tokens,
        stamps,
        xy[:, 0],
        xy[:, 1],
        0.0,
        np.cos(ego.yaw / 2),
        0.0,
        0.0,
        np.sin(ego.yaw / 2),
        v[:, 0],
        v[:, 1],
        0.0,
        a[:, 0],
        a[:, 1],
        0.0,
        0.0,
        0.0,
        ego.yaw_rate,
        plan.spec.epsg,
        log_token,
    )


def _pickled(value: list) -> bytes:
    return pickle.dumps(value, protocol=4)


def _sensor_rows(
    plan: LogPlan,
    key: tuple,
    log_token: bytes,
    clock: Clock,
    lidar_tokens: list[bytes],
    ego_tokens: list[bytes],
    scene_tokens: list[bytes],
) -> Tables:
    """lidar, lidar_pc, camera and image: a merged point cloud in the ego frame and one front camera."""
    lidar_token = _tokens((*key, "lidar"), 1)[0]
    camera_token = _tokens((*key, "camera"), 1)[0]
    image_tokens = _tokens((*key, "image"), len(clock.image_us))
    lidar_next, lidar_prev = _chain(lidar_tokens)
    image_next, image_prev = _chain(image_tokens)
    intrinsic = [[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]]
    return {
        "lidar": [
            (
                lidar_token,
                log_token,
                LIDAR_CHANNEL,
                "",
                _pickled([0.0, 0.0, 0.0]),
                _pickled([1.0, 0.0, 0.0, 0.0]),
            )
        ],
        "lidar_pc": _rows(
            lidar_tokens,
            lidar_next,
            lidar_prev,
            ego_tokens,
            lidar_token,
            [scene_tokens[i // PCS_PER_SCENE] for i in range(len(lidar_tokens))],
            [f"{plan.name}/{LIDAR_CHANNEL}/{t.hex()}.pcd" for t in lidar_tokens],
            clock.lidar_us,
        ),
        "camera": [
            (
                camera_token,
                log_token,
                CAMERA_CHANNEL,
                "",
                _pickled([1.7, 0.0, 1.5]),
                _pickled([0.5, -0.5, 0.5, -0.5]),
                _pickled(intrinsic),
                _pickled([-0.35, 0.12, 0.0, 0.0, -0.02]),
                1920,
                1080,
            )
        ],
        "image": _rows(
            image_tokens,
            image_next,
            image_prev,
            _pick(ego_tokens, clock.image_sweeps),
            camera_token,
            [f"{plan.name}/{CAMERA_CHANNEL}/{t.hex()}.jpg" for t in image_tokens],
            clock.image_us,
        ),
    }


def _scene_rows(
    index: MapIndex,
    plan: LogPlan,
    key: tuple,
    log_token: bytes,
    scene_tokens: list[bytes],
    ego_tokens: list[bytes],
    lane_at: np.ndarray,
) -> list[Row]:
    """Scenes of 400 sweeps; the goal is the ego pose at the scene end, the route runs a bit past it."""
    lookahead = round(ROUTE_LOOKAHEAD_S * LIDAR_HZ)
    rows = []
    for s, token in enumerate(scene_tokens):
        first, last = s * PCS_PER_SCENE, (s + 1) * PCS_PER_SCENE - 1
        rows.append(
            (
                token,
                log_token,
                f"scene-{s:04d}",
                ego_tokens[last],
                _route(index, lane_at[first : last + 1 + lookahead]),
            )
        )
    return rows


def _tag_rows(key: tuple, lidar_tokens: list[bytes], types: list[list[str]]) -> list[Row]:
    pairs = [(lidar_tokens[i], kind) for i, kinds in enumerate(types) for kind in kinds]
    tokens = _tokens((*key, "scenario_tag"), len(pairs))
    return [(t, sweep_token, kind, None) for t, (sweep_token, kind) in zip(tokens, pairs, strict=True)]


def _traffic_light_rows(
    city: SimulatedCity,
    index: MapIndex,
    key: tuple,
    clock: Clock,
    lidar_tokens: list[bytes],
    ego_xy: np.ndarray,
) -> list[Row]:
    """Per sweep, the status of every signalised connector whose start lies near the ego."""
    connectors = [lane for lane in index.lanes if lane.is_connector and lane.signal_id is not None]
    if not connectors:
        return []
    fids = np.array([index.lane(lane.lane_id) for lane in connectors])
    column = np.array([city.signal_ids.index(lane.signal_id) for lane in connectors])
    starts = np.array([lane.centerline[0] for lane in connectors])
    states = city.signal_state_at(clock.sim_s(clock.lidar_us))[:, column]
    near = np.linalg.norm(starts[None] - ego_xy[:, None], axis=-1) <= TRAFFIC_LIGHT_RADIUS_M
    sweep, conn = np.nonzero(near)
    status = np.array([STATUS_OF_SIGNAL[signal] for signal in sorted(Signal)], dtype=object)
    return _rows(
        _tokens((*key, "traffic_light_status"), len(sweep)),
        _pick(lidar_tokens, sweep),
        fids[conn],
        status[states[sweep, conn]],
    )


def _pick(tokens: list[bytes], index: np.ndarray) -> list[bytes | None]:
    """Tokens at ``index``, None where the index is negative (no such row)."""
    return [tokens[i] if i >= 0 else None for i in index.tolist()]


def _object_rows(
    city: SimulatedCity,
    plan: LogPlan,
    key: tuple,
    clock: Clock,
    lidar_tokens: list[bytes],
    ego_xy: np.ndarray,
) -> Tables:
    """category, track and lidar_box: one track per agent seen in the log, boxes chained along each track."""
    tracks = city.tracks
    boxes = _boxes(tracks, plan.span.agent_index, clock.sim_s(clock.lidar_us), ego_xy)
    category_tokens = _tokens((city.seed, "category"), len(CATEGORIES))
    category_of = dict(zip(CATEGORIES, category_tokens, strict=True))
    seen = np.unique(boxes.agent)
    track_tokens = dict(zip(seen.tolist(), _tokens((*key, "track"), len(seen)), strict=True))
    return {
        "category": [(t, name, f"{name}.") for name, t in category_of.items()],
        "track": [
            (
                track_tokens[n],
                category_of[CATEGORY_OF_KIND[AgentKind(tracks.kind[n])]],
                float(tracks.extent[n, 1]),
                float(tracks.extent[n, 0]),
                float(tracks.extent[n, 2]),
            )
            for n in seen.tolist()
        ],
        "lidar_box": _box_rows(
            _tokens((*key, "lidar_box"), len(boxes.sweep)),
            lidar_tokens,
            track_tokens,
            boxes.sweep,
            boxes.agent,
            boxes.xy + plan.origin,
            tracks.extent.astype(np.float64)[boxes.agent],
            boxes.velocity,
            boxes.yaw,
            tracks.confidence.astype(np.float64)[boxes.agent],
        ),
    }


def _box_rows(
    box_tokens: list[bytes],
    lidar_tokens: list[bytes],
    track_tokens: Sequence[bytes] | Mapping[int, bytes],
    sweep: np.ndarray,
    obj: np.ndarray,
    xy: np.ndarray,
    extent: np.ndarray,
    velocity: np.ndarray,
    yaw: np.ndarray,
    confidence: np.ndarray | float,
) -> list[Row]:
    """lidar_box rows, one per (sweep, object) pair: map-frame centre ``xy``, extent (length, width, height),
    velocity (n, 2), yaw and confidence; each object's boxes are chained (next / prev) in sweep order."""
    along = np.lexsort((sweep, obj))
    same = obj[along[1:]] == obj[along[:-1]]
    next_box, prev_box = np.full(len(along), -1), np.full(len(along), -1)
    next_box[along[:-1][same]] = along[1:][same]
    prev_box[along[1:][same]] = along[:-1][same]
    return _rows(
        box_tokens,
        _pick(lidar_tokens, sweep),
        [track_tokens[n] for n in obj.tolist()],
        _pick(box_tokens, next_box),
        _pick(box_tokens, prev_box),
        xy[:, 0],
        xy[:, 1],
        extent[:, 2] / 2,
        extent[:, 1],
        extent[:, 0],
        extent[:, 2],
        velocity[:, 0],
        velocity[:, 1],
        0.0,
        yaw,
        confidence,
    )


def _static_boxes(tracks: Tracks) -> list[shapely.Polygon]:
    """The boxes of the city's static agents (parked cars, street furniture), where they stand."""
    static = np.flatnonzero(tracks.parked | (tracks.kind == AgentKind.UNKNOWN))
    return [box(tracks.position[0, n], float(tracks.yaw[0, n]), float(tracks.extent[n, 0]), float(tracks.extent[n, 1]))
            for n in static.tolist()]


def _work_zone_rows(zone: WorkZone, city: SimulatedCity, plan: LogPlan, key: tuple, lidar_tokens: list[bytes],
                    ego_xy: np.ndarray) -> Tables:
    """track and lidar_box rows of a road-works site (appended after the city's agents, tokens of their own keys):
    each object is a track of its static category, boxed at every sweep that has it within ``BOX_RADIUS_M``."""
    near = np.linalg.norm(zone.position[None] - ego_xy[:, None], axis=-1) <= BOX_RADIUS_M  # (sweeps, objects)
    obj, sweep = np.nonzero(near.T)  # grouped by object, sweeps in time order
    category_of = dict(zip(CATEGORIES, _tokens((city.seed, "category"), len(CATEGORIES)), strict=True))
    track_tokens = _tokens((*key, "work_zone_track"), len(zone.category))
    return {
        "track": [(track_tokens[n], category_of[zone.category[n]], float(zone.extent[n, 1]), float(zone.extent[n, 0]),
                   float(zone.extent[n, 2])) for n in np.unique(obj).tolist()],  # objects the log sees
        "lidar_box": _box_rows(
            _tokens((*key, "work_zone_box"), len(obj)),
            lidar_tokens,
            track_tokens,
            sweep,
            obj,
            zone.position[obj] + plan.origin,
            zone.extent[obj],
            np.zeros((len(obj), 2)),  # static
            np.angle(np.exp(1j * zone.yaw[obj])),
            WORK_ZONE_CONFIDENCE,
        ),
    }


def _write_db(path: Path, tables: Tables) -> None:
    """One log database, built under a temporary name and renamed when complete."""
    partial = path.with_name(path.name + ".partial")
    partial.unlink(missing_ok=True)
    connection = sqlite3.connect(partial)
    try:
        connection.execute("PRAGMA journal_mode = OFF")
        connection.execute("PRAGMA synchronous = OFF")
        for table, rows in tables.items():
            connection.execute(create_table_sql(table))
            connection.executemany(
                f"INSERT INTO {table} VALUES ({', '.join('?' * len(TABLES[table]))})", rows
            )
        connection.commit()
        connection.execute("VACUUM")
    finally:
        connection.close()
    os.replace(partial, path)

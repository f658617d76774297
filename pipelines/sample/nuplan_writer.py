"""Write a SimulatedCity as a nuPlan release: one SQLite log per host span and the four GPKG maps.

The same city is placed in each map's own UTM zone (``MAP_ORIGINS``); a log's poses and boxes carry the
offset of the map it is dealt to (round-robin over ``MAP_ORDER``). Singapore is not mirrored to left-hand
traffic: its map and logs are the right-hand city at a Singapore UTM position. Everything is deterministic
from the city: tokens are a keyed bijective hash of the row index, jitter comes from seeded generators, GDAL's
timestamp is pinned, and SQLite files are written by the same statements in the same order. Logs are named by
a start time that grows with the span index, so sorted log names follow ``cut_spans`` order.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import sqlite3
from collections.abc import Iterator
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import shapely

from pipelines.atomic import write_text_atomic
from pipelines.datasets.nuplan.schema import (
    CATEGORIES,
    LIDAR_CHANNEL,
    LIDAR_HZ,
    MAP_LAYERS,
    MAPS,
    MAPS_JSON,
    META_LAYER,
    MIN_SCENES_PER_LOG,
    PROJECTED_CRS_KEY,
    REAR_AXLE_TO_CENTER,
    SCENE_MAX_S,
    STOP_POLYGON_TRAFFIC_LIGHT,
    TABLES,
    MapSpec,
    create_table_sql,
)
from pipelines.sample.city import AgentKind, Lane, RoadMap, Signal, SimulatedCity, Tracks
from pipelines.sample.scenes import Span, cut_spans
from pipelines.sample.street_objects import WorkZone, box, work_zone

MAP_ORDER = ("us-nv-las-vegas-strip", "us-ma-boston", "us-pa-pittsburgh-hazelwood", "sg-one-north")
MAP_ORIGINS: dict[str, tuple[float, float]] = {  # where the city origin sits in each map's UTM zone
    "us-nv-las-vegas-strip": (664000.0, 3997000.0),
    "us-ma-boston": (332000.0, 4690000.0),
    "us-pa-pittsburgh-hazelwood": (586000.0, 4477000.0),
    "sg-one-north": (365000.0, 143000.0),
}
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
GDAL_OPTIONS = {
    "OGR_CURRENT_DATE": "2021-06-01T00:00:00.000Z",  # gpkg_contents.last_change, pinned: byte-identical maps
    "OGR_SQLITE_SYNCHRONOUS": "OFF",  # no fsync per layer (10x faster); files are renamed only when complete
}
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
# The release leaves some speed limits unmapped (speed_limit_mps NULL): the sample leaves out those of every lane and
# connector of one roadblock (lane group / lane group connector) in UNMAPPED_SPEED_EVERY, by its fid.
UNMAPPED_SPEED_EVERY = 5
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
        _write_maps(road_map, index, Path(out_dir) / "maps")
    split_dir = Path(out_dir) / SPLITS / split
    split_dir.mkdir(parents=True, exist_ok=True)
    for plan in _log_plans(city.seed, spans):
        _write_db(split_dir / f"{plan.name}.db", _log_tables(city, index, plan))


# ----------------------------------------------------------------------------------------------- map

JOIN_PREFIX = "J_"  # the lane connectors that join consecutive lane groups of a road (``nuplan_road_map``)


def nuplan_road_map(road_map: RoadMap) -> RoadMap:
    """The city as a nuPlan map holds it: lanes meet only through lane connectors (the devkit's lane graph
    alternates lanes and connectors: a lane's outgoing edges are the connectors whose ``exit_lane_fid`` it is).
    Where the city links a lane straight to the next group's lane, that lane ends one vertex earlier (its boundaries
    too) and a connector ``J_<lane id>`` over the cut piece (one vertex step, 2 m) joins it to its successor, in a
    lane group connector ``J_<group id>`` per pair of groups. Intersection connectors are unchanged."""
    lanes = dict(road_map.lanes)
    boundaries = dict(road_map.boundaries)
    trimmed: set[str] = set()
    for lane in road_map.lanes.values():
        joins = [s for s in lane.successors if not road_map.lanes[s].is_connector] if not lane.is_connector else []
        if not joins:
            continue
        (successor,) = joins  # a city lane continues into at most one lane of the next group
        cid = f"{JOIN_PREFIX}{lane.lane_id}"
        pieces = {side: getattr(lane, side)[-2:] for side in ("centerline", "left_boundary", "right_boundary")}
        for bid in (lane.left_boundary_id, lane.right_boundary_id):  # shared by neighbours: cut once
            if bid not in trimmed:
                boundaries[bid] = boundaries[bid][:-1]
                trimmed.add(bid)
        boundaries[f"{cid}_bl"], boundaries[f"{cid}_br"] = pieces["left_boundary"], pieces["right_boundary"]
        lanes[cid] = Lane(cid, pieces["centerline"], pieces["left_boundary"], pieces["right_boundary"], f"{cid}_bl",
                          f"{cid}_br", (successor,), (lane.lane_id,), None, None, lane.speed_limit_mps,
                          f"{JOIN_PREFIX}{lane.group_id}", lane.lane_index, is_connector=True, turn="straight")
        lanes[lane.lane_id] = replace(
            lanes[lane.lane_id], centerline=lane.centerline[:-1], left_boundary=lane.left_boundary[:-1],
            right_boundary=lane.right_boundary[:-1],
            successors=tuple(cid if s == successor else s for s in lanes[lane.lane_id].successors))
        lanes[successor] = replace(lanes[successor], predecessors=tuple(
            cid if p == lane.lane_id else p for p in lanes[successor].predecessors))
    return replace(road_map, lanes=lanes, boundaries=boundaries)


@dataclass(frozen=True)
class MapIndex:
    """Integer fids of every city object, unique across the whole map, so roadblock ids never collide."""

    fids: dict[str, dict[str, int]]  # namespace -> city id -> fid
    lanes: tuple[Lane, ...]  # road lanes and connectors, in fid order
    connector_intersection: dict[str, int | None]  # connector lane id -> fid of the intersection holding it

    @staticmethod
    def build(road_map: RoadMap) -> MapIndex:
        namespaces = {
            "lane": list(road_map.lanes),
            "boundary": list(road_map.boundaries),
            "group": list(dict.fromkeys(lane.group_id for lane in road_map.lanes.values())),
            "stop": list(road_map.traffic_lights),
            "light": list(road_map.traffic_lights),
            "crosswalk": list(road_map.crosswalks),
            "intersection": list(road_map.intersections),
            "road_segment": list(road_map.road_segments),
            "carpark": list(road_map.carpark_areas),
            "walkway": list(road_map.walkways),
        }
        fids, next_fid = {}, 1
        for namespace, ids in namespaces.items():
            fids[namespace] = {key: next_fid + i for i, key in enumerate(ids)}
            next_fid += len(ids)
        return MapIndex(fids, tuple(road_map.lanes.values()), _connector_intersections(road_map, fids))

    def lane(self, lane_id: str) -> int:
        return self.fids["lane"][lane_id]

    def group_of(self, lane: Lane) -> int:
        return self.fids["group"][lane.group_id]


def _connector_intersections(road_map: RoadMap, fids: dict[str, dict[str, int]]) -> dict[str, int | None]:
    """The intersection polygon containing each connector's midpoint (None if it lies in none)."""
    ids = list(road_map.intersections)
    polygons = [shapely.Polygon(road_map.intersections[i]) for i in ids]
    found = {}
    for lane in road_map.lanes.values():
        if lane.is_connector:
            middle = shapely.Point(lane.centerline[len(lane.centerline) // 2])
            hits = [i for i, polygon in zip(ids, polygons, strict=True) if polygon.contains(middle)]
            found[lane.lane_id] = fids["intersection"][hits[0]] if hits else None
    return found


@dataclass(frozen=True)
class Layer:
    """One GPKG layer in the city frame: geometries (None for an attribute table) and equal-length columns."""

    name: str
    geometries: list[shapely.Geometry] | None
    columns: dict[str, list]


def _lane_polygon(left: np.ndarray, right: np.ndarray) -> shapely.Polygon:
    return shapely.Polygon(np.concatenate([left, right[::-1]]))


def _group_polygon(lanes: list[Lane]) -> shapely.Polygon:
    """A lane group's outline: its leftmost lane's left boundary and its rightmost lane's right boundary."""
    ordered = sorted(lanes, key=lambda lane: lane.lane_index)
    return _lane_polygon(ordered[0].left_boundary, ordered[-1].right_boundary)


def _area_layer(name: str, areas: dict[str, np.ndarray], fids: dict[str, int]) -> Layer:
    return Layer(name, [shapely.Polygon(ring) for ring in areas.values()], {"fid": [fids[i] for i in areas]})


def _speed_limit(index: MapIndex, lane: Lane) -> float | None:
    """``speed_limit_mps`` as the map holds it: the lane's limit, or None (NULL) for the unmapped roadblocks."""
    return None if index.group_of(lane) % UNMAPPED_SPEED_EVERY == 0 else lane.speed_limit_mps


def _lane_layers(index: MapIndex) -> list[Layer]:
    """Lanes, connectors, their baseline paths and per-connector polygons."""
    lanes = [lane for lane in index.lanes if not lane.is_connector]
    connectors = [lane for lane in index.lanes if lane.is_connector]
    boundary = index.fids["boundary"]
    stop = index.fids["stop"]
    return [
        Layer(
            "lanes_polygons",
            [_lane_polygon(lane.left_boundary, lane.right_boundary) for lane in lanes],
            {
                "fid": [index.lane(lane.lane_id) for lane in lanes],
                "lane_fid": [index.lane(lane.lane_id) for lane in lanes],
                "lane_group_fid": [index.group_of(lane) for lane in lanes],
                "lane_index": [lane.lane_index for lane in lanes],
                "left_boundary_fid": [boundary[lane.left_boundary_id] for lane in lanes],
                "right_boundary_fid": [boundary[lane.right_boundary_id] for lane in lanes],
                "speed_limit_mps": [_speed_limit(index, lane) for lane in lanes],
            },
        ),
        Layer(
            "lane_connectors",
            [shapely.LineString(lane.centerline) for lane in connectors],
            {
                "fid": [index.lane(lane.lane_id) for lane in connectors],
                "exit_lane_fid": [index.lane(lane.predecessors[0]) for lane in connectors],
                "entry_lane_fid": [index.lane(lane.successors[0]) for lane in connectors],
                "lane_group_connector_fid": [index.group_of(lane) for lane in connectors],
                "speed_limit_mps": [_speed_limit(index, lane) for lane in connectors],
                "traffic_light_stop_line_fids": [
                    str(stop[lane.signal_id]) if lane.signal_id else "" for lane in connectors
                ],
                "intersection_fid": [index.connector_intersection[lane.lane_id] for lane in connectors],
            },
        ),
        Layer(
            "baseline_paths",
            [shapely.LineString(lane.centerline) for lane in index.lanes],
            {
                "fid": [index.lane(lane.lane_id) for lane in index.lanes],
                "lane_fid": [None if lane.is_connector else index.lane(lane.lane_id) for lane in index.lanes],
                "lane_connector_fid": [
                    index.lane(lane.lane_id) if lane.is_connector else None for lane in index.lanes
                ],
            },
        ),
        Layer(
            "gen_lane_connectors_scaled_width_polygons",
            [_lane_polygon(lane.left_boundary, lane.right_boundary) for lane in connectors],
            {
                "fid": [index.lane(lane.lane_id) for lane in connectors],
                "lane_connector_fid": [index.lane(lane.lane_id) for lane in connectors],
                "left_boundary_fid": [boundary[lane.left_boundary_id] for lane in connectors],
                "right_boundary_fid": [boundary[lane.right_boundary_id] for lane in connectors],
            },
        ),
    ]


def _group_layers(road_map: RoadMap, index: MapIndex) -> list[Layer]:
    """Lane groups (roadblocks) and lane group connectors (roadblock connectors)."""
    groups: dict[str, list[Lane]] = {}
    for lane in index.lanes:
        groups.setdefault(lane.group_id, []).append(lane)
    roads = [members for members in groups.values() if not members[0].is_connector]
    joins = [members for members in groups.values() if members[0].is_connector]
    group = index.fids["group"]
    return [
        Layer(
            "lane_groups_polygons",
            [_group_polygon(members) for members in roads],
            {"fid": [group[members[0].group_id] for members in roads]},
        ),
        Layer(
            "lane_group_connectors",
            [_group_polygon(members) for members in joins],
            {
                "fid": [group[members[0].group_id] for members in joins],
                "from_lane_group_fid": [index.group_of(road_map.lanes[m[0].predecessors[0]]) for m in joins],
                "to_lane_group_fid": [index.group_of(road_map.lanes[m[0].successors[0]]) for m in joins],
                "intersection_fid": [index.connector_intersection[m[0].lane_id] for m in joins],
            },
        ),
    ]


def _feature_layers(road_map: RoadMap, index: MapIndex) -> list[Layer]:
    """Boundaries, stop lines, lights and the area layers."""
    fids = index.fids
    lights = road_map.traffic_lights
    return [
        Layer(
            "boundaries",
            [shapely.LineString(line) for line in road_map.boundaries.values()],
            {"fid": list(fids["boundary"].values())},
        ),
        Layer(
            "stop_polygons",
            [shapely.LineString(light.stop_line).buffer(0.5, cap_style="flat") for light in lights.values()],
            {
                "fid": [fids["stop"][i] for i in lights],
                "stop_polygon_type_fid": [STOP_POLYGON_TRAFFIC_LIGHT] * len(lights),
            },
        ),
        Layer(
            "traffic_lights",
            [shapely.Point(light.position) for light in lights.values()],
            {"fid": [fids["light"][i] for i in lights]},
        ),
        Layer(
            "crosswalks",
            [shapely.Polygon(c.polygon) for c in road_map.crosswalks.values()],
            {"fid": [fids["crosswalk"][i] for i in road_map.crosswalks]},
        ),
        _area_layer("intersections", road_map.intersections, fids["intersection"]),
        _area_layer("road_segments", road_map.road_segments, fids["road_segment"]),
        _area_layer("carpark_areas", road_map.carpark_areas, fids["carpark"]),
        _area_layer("walkways", road_map.walkways, fids["walkway"]),
        Layer("generic_drivable_areas", [], {"fid": []}),
        Layer("dubins_nodes", [], {"fid": []}),
    ]


def _meta_layer(spec: MapSpec) -> Layer:
    rows = {"name": spec.name, "version": spec.version, PROJECTED_CRS_KEY: spec.crs}
    return Layer(META_LAYER, None, {"key": list(rows), "value": list(rows.values())})


def _field(values: list) -> tuple[np.ndarray, np.ndarray | None]:
    """A GDAL field array and its null mask (None when nothing is null)."""
    present = [v for v in values if v is not None]
    if present and isinstance(present[0], str):
        return np.array(values, dtype=object), None
    dtype = np.int64 if all(isinstance(v, int | np.integer) for v in present) else np.float64
    mask = np.array([v is None for v in values], dtype=bool)
    data = np.array([0 if v is None else v for v in values], dtype=dtype)
    return data, (mask if mask.any() else None)


def _write_layer(path: Path, layer: Layer, spec: MapSpec, origin: np.ndarray, append: bool) -> None:
    fields = [_field(values) for values in layer.columns.values()]
    geometry_type = MAP_LAYERS[layer.name][0]
    geometry = None
    if layer.geometries is not None:
        moved = shapely.transform(np.array(layer.geometries, dtype=object), lambda xy: xy + origin)
        geometry = np.array(shapely.to_wkb(moved), dtype=object)
    pyogrio.raw.write(
        path,
        geometry,
        [data for data, _ in fields],
        list(layer.columns),
        field_mask=[m for _, m in fields],
        layer=layer.name,
        driver="GPKG",
        geometry_type=geometry_type,
        crs=spec.crs if geometry_type else None,
        append=append,
    )


@contextlib.contextmanager
def _gdal_options(options: dict[str, str]) -> Iterator[None]:
    """Set GDAL config options for the duration of a block, restoring the previous values."""
    previous = {name: pyogrio.get_gdal_config_option(name) for name in options}
    pyogrio.set_gdal_config_options(options)
    try:
        yield
    finally:
        pyogrio.set_gdal_config_options(previous)


def _write_maps(road_map: RoadMap, index: MapIndex, maps_dir: Path) -> None:
    """All four maps (the devkit opens every one) and the maps catalogue JSON."""
    layers = _lane_layers(index) + _group_layers(road_map, index) + _feature_layers(road_map, index)
    catalogue = {}
    with _gdal_options(GDAL_OPTIONS):
        for spec in MAPS.values():
            path = maps_dir / spec.name / spec.version / "map.gpkg"
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_name("map.partial.gpkg")
            partial.unlink(missing_ok=True)
            map_layers = [*layers, _meta_layer(spec)]
            for i, layer in enumerate(map_layers):
                _write_layer(partial, layer, spec, np.array(MAP_ORIGINS[spec.name]), append=i > 0)
            os.replace(partial, path)
            catalogue[spec.name] = {"version": spec.version, "layers": _describe(map_layers)}
    write_text_atomic(maps_dir / MAPS_JSON, json.dumps(catalogue, indent=2, sort_keys=True) + "\n")


def _describe(layers: list[Layer]) -> dict[str, dict]:
    return {
        layer.name: {
            "geometry_type": MAP_LAYERS[layer.name][0],
            "feature_count": len(next(iter(layer.columns.values()))),
            "columns": list(layer.columns),
        }
        for layer in layers
    }


# ------------------------------------------------------------------------------------------------ logs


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


def _to_ego_frame(vectors: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * vectors[:, 0] + s * vectors[:, 1], -s * vectors[:, 0] + c * vectors[:, 1]], axis=-1)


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
    return EgoMotion(xy, yaw, _to_ego_frame(velocity, yaw), _to_ego_frame(acceleration, yaw), rate)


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
    box_tokens = _tokens((*key, "lidar_box"), len(boxes.sweep))
    along = np.lexsort((boxes.sweep, boxes.agent))
    same = boxes.agent[along[1:]] == boxes.agent[along[:-1]]
    next_box, prev_box = np.full(len(along), -1), np.full(len(along), -1)
    next_box[along[:-1][same]] = along[1:][same]
    prev_box[along[1:][same]] = along[:-1][same]
    extent = tracks.extent.astype(np.float64)[boxes.agent]  # length, width, height
    xy = boxes.xy + plan.origin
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
        "lidar_box": _rows(
            box_tokens,
            _pick(lidar_tokens, boxes.sweep),
            [track_tokens[n] for n in boxes.agent.tolist()],
            _pick(box_tokens, next_box),
            _pick(box_tokens, prev_box),
            xy[:, 0],
            xy[:, 1],
            extent[:, 2] / 2,
            extent[:, 1],
            extent[:, 0],
            extent[:, 2],
            boxes.velocity[:, 0],
            boxes.velocity[:, 1],
            0.0,
            boxes.yaw,
            tracks.confidence.astype(np.float64)[boxes.agent],
        ),
    }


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
    obj, sweep = np.nonzero(near.T)  # grouped by object, sweeps in time order: chains are consecutive rows
    category_of = dict(zip(CATEGORIES, _tokens((city.seed, "category"), len(CATEGORIES)), strict=True))
    track_tokens = _tokens((*key, "work_zone_track"), len(zone.category))
    box_tokens = _tokens((*key, "work_zone_box"), len(obj))
    same = np.concatenate([obj[1:] == obj[:-1], [False]])
    next_box = np.where(same, np.arange(len(obj)) + 1, -1)
    prev_box = np.concatenate([[-1], np.where(same[:-1], np.arange(len(obj) - 1), -1)])
    xy, extent = zone.position[obj] + plan.origin, zone.extent[obj]
    return {
        "track": [(track_tokens[n], category_of[zone.category[n]], float(zone.extent[n, 1]), float(zone.extent[n, 0]),
                   float(zone.extent[n, 2])) for n in np.unique(obj).tolist()],  # objects the log sees
        "lidar_box": _rows(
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
            0.0,
            0.0,
            0.0,
            np.angle(np.exp(1j * zone.yaw[obj])),
            WORK_ZONE_CONFIDENCE,
        ) if len(obj) else [],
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

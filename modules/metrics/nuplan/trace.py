"""Inputs of the nuPlan metrics: the ego's trace, the other objects per frame, and the small map protocol the rules
query (with a shapely implementation).

The devkit's ``EgoState`` (nuplan/common/actor_state/ego_state.py) is anchored at the rear axle: its pose, velocity
and acceleration are the rear axle's, in the ego frame, and its footprint (``car_footprint``) is the box centred
``rear_axle_to_center`` metres ahead of the rear axle along the heading. ``EgoTrace`` keeps the same convention;
``EgoTrace.from_center`` converts a centre pose the way ``CarFootprint.build_from_center`` does (the rear axle lies
``rear_axle_to_center`` behind the centre). Objects (``TrackedObject.box``) are centre boxes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol

import numpy as np
import shapely
from shapely.geometry import LineString, Point

from modules.metrics.boxes import box_corners_np

FRAME_PERIOD_S = 0.1  # nuPlan's 10 Hz simulation step (the devkit's 0.1 s interval)


class MetricCategory(StrEnum):
    """What an object is, as the metrics group it (nuplan/planning/metrics/utils/collision_utils.py: ``VRU_types`` =
    pedestrian, bicycle; ``object_types`` = traffic cone, barrier, czone sign, generic object; else vehicle)."""

    VEHICLE = "vehicle"
    PEDESTRIAN = "pedestrian"
    BICYCLE = "bicycle"
    STATIC = "static"


# The devkit's TrackedObjectType names that count as static objects (collision_utils.object_types).
STATIC_NAMES = ("barrier", "traffic_cone", "generic_object", "czone_sign", "static")


def as_category(value: str | MetricCategory) -> MetricCategory:
    """A ``MetricCategory`` from an enum member or a devkit type name (``'traffic_cone'`` -> STATIC)."""
    if isinstance(value, MetricCategory):
        return value
    name = str(value).lower()
    if name in STATIC_NAMES:
        return MetricCategory.STATIC
    try:
        return MetricCategory(name)
    except ValueError:
        raise ValueError(f"unknown object category {value!r}: expected vehicle, pedestrian, bicycle or one of "
                         f"{', '.join(STATIC_NAMES)}") from None


def _finite(name: str, array: np.ndarray) -> None:
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or inf values")


def _times(times: np.ndarray) -> np.ndarray:
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or len(times) < 2:
        raise ValueError(f"times must be a 1-D array of at least 2 frames, got shape {times.shape}")
    _finite("times", times)
    if not np.all(np.diff(times) > 0):
        raise ValueError("times must be strictly increasing")
    return times


def box_polygons(boxes: np.ndarray) -> np.ndarray:
    """Shapely polygons of boxes [..., 5] (x, y, yaw, length, width) -> object array [...], corners in the devkit's
    order front-left, rear-left, rear-right, front-right (``OrientedBox.all_corners``,
    nuplan/common/actor_state/oriented_box.py; ``modules.metrics.boxes.CORNER_SIGNS``)."""
    corners = box_corners_np(boxes[..., 0], boxes[..., 1], boxes[..., 2], boxes[..., 3], boxes[..., 4])
    return shapely.polygons(corners)


def boxes_collide(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The devkit's ``in_collision`` (oriented_box.py) for broadcast box arrays [..., 5]: a radius pre-check (centre
    distance strictly below the sum of the half diagonals) and then shapely's ``intersects`` (touching counts)."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    radius = (np.hypot(a[..., 3], a[..., 4]) + np.hypot(b[..., 3], b[..., 4])) / 2.0
    near = np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]) < radius
    out = np.zeros(a.shape[:-1], dtype=bool)
    if near.any():
        out[near] = shapely.intersects(box_polygons(a[near]), box_polygons(b[near]))
    return out


def relative_angle(origin: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """Angle [rad] between the heading of poses ``origin`` [..., 3] and the direction to ``target_xy`` [..., 2]
    (``get_agent_relative_angle``, nuplan/planning/simulation/observation/idm/utils.py); NaN when they coincide."""
    d = np.asarray(target_xy)[..., :2] - np.asarray(origin)[..., :2]
    norm = np.hypot(d[..., 0], d[..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        dot = (np.cos(origin[..., 2]) * d[..., 0] + np.sin(origin[..., 2]) * d[..., 1]) / norm
        return np.arccos(dot)


def is_ahead(origin: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """``is_agent_ahead`` (idm/utils.py): relative angle below its 30 degree default tolerance."""
    with np.errstate(invalid="ignore"):
        return relative_angle(origin, target_xy) < np.deg2rad(30.0)


def is_behind(origin: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """``is_agent_behind`` (idm/utils.py): relative angle above its 150 degree default tolerance."""
    with np.errstate(invalid="ignore"):
        return relative_angle(origin, target_xy) > np.deg2rad(150.0)


@dataclass(frozen=True)
class EgoTrace:
    """One scenario's ego, frame by frame, in the devkit's rear-axle convention.

    times [T] s (10 Hz in nuPlan), rear_axle [T, 3] (x, y, yaw), velocity / acceleration [T, 2] (longitudinal,
    lateral) of the rear axle in the ego frame (``DynamicCarState.rear_axle_velocity_2d`` / ``_acceleration_2d``),
    yaw_rate / yaw_acceleration [T] (``angular_velocity`` / ``angular_acceleration``; None: derived from the
    unwrapped heading with ``np.gradient``), and the footprint: length, width and the rear-axle-to-centre offset
    (the devkit's Pacifica: 5.176 m, 2.297 m, 1.461 m in ``get_pacifica_parameters``).
    """

    times: np.ndarray
    rear_axle: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    length: float
    width: float
    rear_axle_to_center: float
    yaw_rate: np.ndarray | None = None
    yaw_acceleration: np.ndarray | None = None

    def __post_init__(self) -> None:
        times = _times(self.times)
        n = len(times)
        arrays = {"rear_axle": (3,), "velocity": (2,), "acceleration": (2,)}
        for name, tail in arrays.items():
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (n, *tail):
                raise ValueError(f"ego {name} must have shape {(n, *tail)} to match times, got {value.shape}")
            _finite(f"ego {name}", value)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "times", times)
        heading = np.unwrap(self.rear_axle[:, 2])
        rates = {"yaw_rate": None, "yaw_acceleration": None}
        for name in rates:
            value = getattr(self, name)
            if value is None:
                base = heading if name == "yaw_rate" else self.yaw_rate
                value = np.gradient(base, times)
            value = np.asarray(value, dtype=np.float64)
            if value.shape != (n,):
                raise ValueError(f"ego {name} must have shape {(n,)} to match times, got {value.shape}")
            _finite(f"ego {name}", value)
            object.__setattr__(self, name, value)
        for name in ("length", "width", "rear_axle_to_center"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or (value <= 0 and name != "rear_axle_to_center"):
                raise ValueError(f"ego {name} must be a finite positive number, got {value}")
            object.__setattr__(self, name, value)

    @classmethod
    def from_center(cls, times: np.ndarray, center: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray,
                    length: float, width: float, rear_axle_to_center: float, **rates: np.ndarray) -> EgoTrace:
        """A trace from centre poses [T, 3]: the rear axle lies ``rear_axle_to_center`` behind the centre along the
        heading (``translate_longitudinally`` in ``CarFootprint.build_from_center``). Velocity / acceleration are
        taken as the rear axle's, as the devkit's ``EgoState.build_from_center`` is given them."""
        center = np.asarray(center, dtype=np.float64)
        if center.ndim != 2 or center.shape[1] != 3:
            raise ValueError(f"ego center poses must have shape [T, 3], got {center.shape}")
        rear = center.copy()
        rear[:, 0] -= rear_axle_to_center * np.cos(center[:, 2])
        rear[:, 1] -= rear_axle_to_center * np.sin(center[:, 2])
        return cls(times, rear, velocity, acceleration, length, width, rear_axle_to_center, **rates)

    @property
    def num_frames(self) -> int:
        return len(self.times)

    @property
    def time_us(self) -> np.ndarray:
        """[T] integer microseconds, the devkit's ``time_point.time_us``."""
        return np.round(self.times * 1e6).astype(np.int64)

    @property
    def center(self) -> np.ndarray:
        """[T, 3] centre poses (``EgoState.center``)."""
        out = self.rear_axle.copy()
        out[:, 0] += self.rear_axle_to_center * np.cos(self.rear_axle[:, 2])
        out[:, 1] += self.rear_axle_to_center * np.sin(self.rear_axle[:, 2])
        return out

    @property
    def speed(self) -> np.ndarray:
        """[T] ``DynamicCarState.speed``: the magnitude of the rear axle's velocity."""
        return np.hypot(self.velocity[:, 0], self.velocity[:, 1])

    @property
    def boxes(self) -> np.ndarray:
        """[T, 5] footprint boxes (centre x, y, yaw, length, width)."""
        c = self.center
        return np.concatenate([c, np.full((len(c), 1), self.length), np.full((len(c), 1), self.width)], axis=1)

    @property
    def corners(self) -> np.ndarray:
        """[T, 4, 2] footprint corners FL, RL, RR, FR (``car_footprint.all_corners()``)."""
        c = self.center
        return box_corners_np(c[:, 0], c[:, 1], c[:, 2], self.length, self.width)


@dataclass(frozen=True)
class ObjectTrace:
    """The other objects of a scenario per frame: boxes [T, A, 5] (centre x, y, yaw, length, width), velocities
    [T, A, 2] (world frame; a static object's are ignored: the devkit gives ``StaticObject`` no velocity), valid
    [T, A], track ids [A] and a category [A] (``MetricCategory`` or a devkit type name)."""

    boxes: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray
    track_ids: Sequence[str]
    categories: Sequence[str | MetricCategory]
    category: tuple[MetricCategory, ...] = field(init=False)

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float64)
        if boxes.ndim != 3 or boxes.shape[2] != 5:
            raise ValueError(f"object boxes must have shape [T, A, 5], got {boxes.shape}")
        t, a = boxes.shape[:2]
        velocities = np.asarray(self.velocities, dtype=np.float64)
        if velocities.shape != (t, a, 2):
            raise ValueError(f"object velocities must have shape {(t, a, 2)}, got {velocities.shape}")
        valid = np.asarray(self.valid, dtype=bool)
        if valid.shape != (t, a):
            raise ValueError(f"object valid mask must have shape {(t, a)}, got {valid.shape}")
        if len(self.track_ids) != a or len(self.categories) != a:
            raise ValueError(f"track_ids and categories must have {a} entries, got {len(self.track_ids)} and "
                             f"{len(self.categories)}")
        if len(set(self.track_ids)) != a:
            raise ValueError("track_ids must be unique")
        _finite("object boxes (valid entries)", boxes[valid])
        _finite("object velocities (valid entries)", velocities[valid])
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "velocities", velocities)
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "category", tuple(as_category(c) for c in self.categories))

    @classmethod
    def empty(cls, num_frames: int) -> ObjectTrace:
        return cls(np.zeros((num_frames, 0, 5)), np.zeros((num_frames, 0, 2)), np.zeros((num_frames, 0), bool), [], [])

    @property
    def num_frames(self) -> int:
        return self.boxes.shape[0]

    @property
    def is_static(self) -> np.ndarray:
        """[A] True for static objects (not an ``Agent`` in the devkit)."""
        return np.array([c is MetricCategory.STATIC for c in self.category], dtype=bool)

    @property
    def speed(self) -> np.ndarray:
        """[T, A] ``velocity.magnitude()`` for agents, 0 for static objects (as ``extract_tracks_speed`` does)."""
        speed = np.hypot(self.velocities[..., 0], self.velocities[..., 1])
        speed[:, self.is_static] = 0.0
        return np.where(self.valid, speed, 0.0)


def check_aligned(ego: EgoTrace, objects: ObjectTrace) -> None:
    """Raise ValueError when the ego and the objects do not share frames."""
    if objects.num_frames != ego.num_frames:
        raise ValueError(f"objects have {objects.num_frames} frames but the ego trace has {ego.num_frames}")


class NuplanMap(Protocol):
    """What the metrics ask of the map (the devkit's ``AbstractMap`` calls they make, nothing more). Ids name lanes
    and lane connectors ("route objects", the devkit's ``GraphEdgeMapObject``)."""

    def route_objects_at(self, xy: np.ndarray) -> list[str]:
        """``get_current_route_objects`` (route_extractor.py): [the lane containing xy] if there is one, else every
        lane connector containing it, else []."""

    def contains(self, obj_id: str, xy: np.ndarray) -> bool:
        """Whether the route object's polygon contains the point (``contains_point``)."""

    def distance_to(self, obj_id: str, xy: np.ndarray) -> float:
        """Distance from the point to the route object's polygon (0 inside)."""

    def is_connector(self, obj_id: str) -> bool:
        """True for a lane connector, False for a lane."""

    def outgoing(self, obj_id: str) -> tuple[str, ...]:
        """Ids of the successors (``outgoing_edges``)."""

    def incoming(self, obj_id: str) -> tuple[str, ...]:
        """Ids of the predecessors (``incoming_edges``)."""

    def roadblock_of(self, obj_id: str) -> str:
        """The roadblock / roadblock-connector id of the route object (``get_roadblock_id``)."""

    def roadblock_contains(self, roadblock_id: str, xy: np.ndarray) -> bool:
        """Whether the roadblock's polygon contains the point."""

    def baseline(self, obj_id: str) -> LineString:
        """The route object's centreline (``baseline_path.linestring``)."""

    def speed_limit(self, obj_id: str) -> float | None:
        """``speed_limit_mps``; None when the map has none."""

    def outside_drivable_m(self, points: np.ndarray) -> np.ndarray:
        """[N] distance of points [N, 2] to the drivable-area layer, 0 inside (``is_in_layer`` and
        ``get_distance_to_nearest_map_object`` on DRIVABLE_AREA); inf when the map has no drivable area."""

    def in_intersection(self, points: np.ndarray) -> np.ndarray:
        """[N] whether points [N, 2] lie in the intersection layer (``is_in_layer(INTERSECTION)``)."""


@dataclass(frozen=True)
class MapLane:
    """One lane or lane connector of ``ShapelyMap``."""

    id: str
    polygon: shapely.Polygon
    baseline: LineString
    roadblock_id: str
    speed_limit: float | None = None
    outgoing: tuple[str, ...] = ()
    is_connector: bool = False


class ShapelyMap:
    """``NuplanMap`` over shapely geometry: lanes and connectors (``MapLane``), optional roadblock polygons (default:
    the union of each roadblock's lanes), the drivable area (default: the union of all lanes) and the intersections.
    """

    def __init__(self, lanes: Sequence[MapLane], drivable_area: shapely.Geometry | None = None,
                 roadblocks: dict[str, shapely.Geometry] | None = None,
                 intersections: shapely.Geometry | None = None) -> None:
        self.lanes = {lane.id: lane for lane in lanes}
        if len(self.lanes) != len(lanes):
            raise ValueError("lane ids must be unique")
        for lane in lanes:
            missing = [o for o in lane.outgoing if o not in self.lanes]
            if missing:
                raise ValueError(f"lane {lane.id} names unknown successors {missing}")
        self._incoming: dict[str, list[str]] = {lane_id: [] for lane_id in self.lanes}
        for lane in lanes:
            for succ in lane.outgoing:
                self._incoming[succ].append(lane.id)
        self._members: dict[str, list[str]] = {}
        for lane in lanes:
            self._members.setdefault(lane.roadblock_id, []).append(lane.id)
        self.roadblocks = {rb: shapely.union_all([self.lanes[i].polygon for i in ids])
                           for rb, ids in self._members.items()}
        self.roadblocks.update(roadblocks or {})
        if drivable_area is None and lanes:
            drivable_area = shapely.union_all([lane.polygon for lane in lanes])
        self.drivable_area = drivable_area
        self.intersections = intersections
        self._ids = list(self.lanes)
        self._tree = shapely.STRtree([self.lanes[i].polygon for i in self._ids])
        for geometry in [self.drivable_area, self.intersections, *self.roadblocks.values()]:
            if geometry is not None:
                shapely.prepare(geometry)

    def route_objects_at(self, xy: np.ndarray) -> list[str]:
        point = Point(float(xy[0]), float(xy[1]))
        hits = np.sort(self._tree.query(point, predicate="within"))  # polygons whose interior holds the point
        inside = [self.lanes[self._ids[i]] for i in hits]
        lanes = [lane.id for lane in inside if not lane.is_connector]
        if lanes:
            return lanes[:1]  # get_one_map_object: a single lane
        return [lane.id for lane in inside if lane.is_connector]

    def contains(self, obj_id: str, xy: np.ndarray) -> bool:
        return bool(self.lanes[obj_id].polygon.contains(Point(float(xy[0]), float(xy[1]))))

    def distance_to(self, obj_id: str, xy: np.ndarray) -> float:
        return float(self.lanes[obj_id].polygon.distance(Point(float(xy[0]), float(xy[1]))))

    def is_connector(self, obj_id: str) -> bool:
        return self.lanes[obj_id].is_connector

    def outgoing(self, obj_id: str) -> tuple[str, ...]:
        return self.lanes[obj_id].outgoing

    def incoming(self, obj_id: str) -> tuple[str, ...]:
        return tuple(self._incoming[obj_id])

    def roadblock_of(self, obj_id: str) -> str:
        return self.lanes[obj_id].roadblock_id

    def roadblock_contains(self, roadblock_id: str, xy: np.ndarray) -> bool:
        return bool(self.roadblocks[roadblock_id].contains(Point(float(xy[0]), float(xy[1]))))

    def baseline(self, obj_id: str) -> LineString:
        return self.lanes[obj_id].baseline

    def interior_edges(self, roadblock_id: str) -> tuple[str, ...]:
        """The lanes or connectors of a roadblock in map order (the devkit's ``RoadBlockGraphEdgeMapObject.
        interior_edges``), () for an unknown one: the IDM planner's route (pipelines/closed_loop/lane_route.py)."""
        return tuple(self._members.get(roadblock_id, ()))

    def containing_any(self, points: np.ndarray) -> list[str]:
        """Ids of the lanes and connectors whose polygon contains at least one of points [N, 2], in map order."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        hits = np.unique(self._tree.query(shapely.points(points), predicate="within")[1])
        return [self._ids[i] for i in hits]

    def speed_limit(self, obj_id: str) -> float | None:
        return self.lanes[obj_id].speed_limit

    def outside_drivable_m(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if self.drivable_area is None:
            return np.full(len(points), np.inf)
        out = np.zeros(len(points))
        inside = shapely.contains_xy(self.drivable_area, points[:, 0], points[:, 1])
        if not inside.all():
            out[~inside] = shapely.distance(shapely.points(points[~inside]), self.drivable_area)
        return out

    def in_intersection(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if self.intersections is None:
            return np.zeros(len(points), dtype=bool)
        return shapely.contains_xy(self.intersections, points[:, 0], points[:, 1])

"""The dataset-agnostic scene representation every reader produces and everything downstream consumes.

A reader turns one scene of a release (a Lyft zarr scene, a nuPlan log resampled to the configured rate)
into a ``SceneRecord``: columnar numpy arrays in the dataset's own world frame (Lyft world, nuPlan UTM),
one row per frame / per agent observation / per lane traffic-light observation. Maps become ``MapRecord``s,
once per map. Read back from the shards, a scene is a ``SceneArrays`` (indexed for window building) and a map a
``MapArrays``. Nothing here depends on a dataset.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class Category(IntEnum):
    """Object classes shared by both datasets, numbered as the nuPlan devkit's ``TrackedObjectType``
    (nuplan/common/actor_state/tracked_objects_types.py). Agents (0-2) feed the model (feature value = the
    integer); the static objects (3-6, the devkit's ``STATIC_OBJECT_TYPES``) are stored apart from the agents
    (``SceneRecord`` / ``SceneArrays`` ``static_*``) and are no model input: only the metrics see them."""

    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2  # the devkit's BICYCLE
    TRAFFIC_CONE = 3
    BARRIER = 4
    CZONE_SIGN = 5
    GENERIC_OBJECT = 6


AGENT_CATEGORIES = frozenset({Category.VEHICLE, Category.PEDESTRIAN, Category.CYCLIST})
STATIC_CATEGORIES = frozenset({Category.TRAFFIC_CONE, Category.BARRIER, Category.CZONE_SIGN, Category.GENERIC_OBJECT})


class LightState(IntEnum):
    """Traffic-light state of a lane in a frame (l5kit's priority order; NONE = no light controls it)."""

    UNKNOWN = 0
    GREEN = 1
    YELLOW = 2
    RED = 3
    NONE = 4


@dataclass
class SceneRecord:
    """One scene: ego poses per frame, agent observations, per-lane light states. Frame-indexed rows."""

    scene_id: str  # unique within the dataset split, stable across runs
    map_id: str
    source: str  # the release file it came from
    timestamp_ns: np.ndarray  # (F,) int64
    ego_xy: np.ndarray  # (F, 2) float64
    ego_yaw: np.ndarray  # (F,) float64
    agent_frame: np.ndarray  # (A,) int32: frame index of each observation, sorted
    agent_track: np.ndarray  # (A,) int64: track id, unique within the scene
    agent_xy: np.ndarray  # (A, 2) float64
    agent_yaw: np.ndarray  # (A,) float32
    agent_velocity: np.ndarray  # (A, 2) float32, world frame, from finite differences of positions
    agent_extent: np.ndarray  # (A, 2) float32 length, width
    agent_category: np.ndarray  # (A,) int8 Category
    light_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))  # (L,)
    light_lane: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (L,) lane id str
    light_state: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # (L,) LightState
    # Static objects (Category 3-6), frame-indexed rows sorted by frame then track, apart from the agents so the
    # model's inputs stay the agents'; empty: none (Lyft has none)
    static_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))  # (S,)
    static_track: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (S,) unique within the scene
    static_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (S, 2) float64 box centre
    static_yaw: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # (S,)
    static_extent: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))  # (S, 2) length, width
    static_category: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # (S,) Category 3-6
    # The scenario's route: roadblock ids (nuPlan ``scene.roadblock_ids``, the map's lane group / lane group
    # connector fids as strings, in driving order). None: the dataset has no routes (Lyft); (): the scene has none.
    route_roadblocks: tuple[str, ...] | None = None

    @property
    def num_frames(self) -> int:
        return len(self.timestamp_ns)


@dataclass
class MapRecord:
    """A map's lanes (centre line + boundaries, resampled) and crosswalks, in the world frame."""

    map_id: str
    lane_id: np.ndarray  # (N,) str
    lane_center: np.ndarray  # (N, P, 2) float64, P points evenly spaced along the lane
    lane_left: np.ndarray  # (N, P, 2)
    lane_right: np.ndarray  # (N, P, 2)
    lane_has_light: np.ndarray  # (N,) bool: some traffic light controls this lane
    crosswalk_id: np.ndarray  # (M,) str
    crosswalk_points: np.ndarray  # (M, Q, 2) float64, the polygon ring resampled to Q points
    meta: dict = field(default_factory=dict)
    # The lane graph (pipelines/lane_graph.py: ``attach_links``), per lane, ids of lanes of this map only; empty
    # arrays = no links known. Successors / predecessors are tuples of ids, left / right one id or None.
    lane_successors: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (N,) tuple[str, ...]
    lane_predecessors: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (N,) tuple[str, ...]
    lane_left_id: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (N,) str | None
    lane_right_id: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (N,) str | None
    # What nuPlan's metrics need, per lane; empty arrays = not known for any lane (Lyft): NaN / None when stored.
    lane_speed_limit: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) m/s, NaN where none
    lane_polygon: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (N,) shapely Polygon | None
    lane_roadblock: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (N,) str | None
    intersection_id: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (K,) str
    intersection_polygon: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (K,) shapely Polygon

    @classmethod
    def empty(cls, map_id: str, points: int, crosswalk_points: int) -> MapRecord:
        """What a missing map converts to under ``allow_missing_map``: no polylines at all."""
        return cls(map_id, np.zeros(0, object), np.zeros((0, points, 2)), np.zeros((0, points, 2)),
                   np.zeros((0, points, 2)), np.zeros(0, bool), np.zeros(0, object),
                   np.zeros((0, crosswalk_points, 2)))


@dataclass
class SceneArrays:
    """One scene's stored content, indexed for fast window building."""

    ego_xy: np.ndarray  # (F, 2) float64
    ego_yaw: np.ndarray  # (F,)
    timestamp_s: np.ndarray  # (F,)
    goal: np.ndarray  # (2,)
    slot: np.ndarray  # (F, K) int32: row of track k at frame f in the agent arrays, -1 if absent
    agent_xy: np.ndarray  # (A, 2)
    agent_yaw: np.ndarray  # (A,)
    agent_velocity: np.ndarray  # (A, 2)
    agent_category: np.ndarray  # (A,)
    agent_extent: np.ndarray  # (A, 2) length, width (collision checks in closed loop)
    light_onehot: np.ndarray  # (F, N_lanes_near, 4) float32: green, yellow, red, unknown per map lane
    lanes: np.ndarray  # (N, P, 6) float64 centre, left, right of the lanes near this scene
    crosswalks: np.ndarray  # (M, Q, 2) float64
    ego_kinematics: np.ndarray  # (F, 7) world-frame vx, vy, ax, ay, unwrapped yaw, yaw rate, yaw acceleration
    # (E, 3) int32 rows (relation, lane, linked lane) over ``lanes``' rows (pipelines/lane_graph.py RELATIONS)
    lane_links: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int32))
    # Static objects (Category 3-6: cones, barriers, construction-zone signs, generic objects), rows sorted by frame;
    # no model input (the agent arrays above hold agents only). Empty: none (Lyft has none).
    static_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))  # (S,)
    static_track: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (S,)
    static_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (S, 2) float64
    static_yaw: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # (S,)
    static_extent: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))  # (S, 2) length, width
    static_category: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))  # (S,) Category 3-6
    # The scenario's route: roadblock ids in driving order (``MapArrays.lane_roadblock`` values); () where none
    route_roadblocks: tuple[str, ...] = ()

    @property
    def num_frames(self) -> int:
        return len(self.ego_xy)

    def static_rows(self, frame: int) -> slice:
        """The rows of the static arrays observed at ``frame``."""
        lo, hi = np.searchsorted(self.static_frame, [frame, frame + 1])
        return slice(int(lo), int(hi))


@dataclass
class MapArrays:
    """One map as read back from the shards, for building features."""

    lane_geometry: np.ndarray  # (N, P, 6) centre, left, right
    lane_has_light: np.ndarray  # (N,)
    lane_index: dict[str, int]
    crosswalks: np.ndarray  # (M, Q, 2)
    lane_links: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int32))  # (E, 3) over the map's lanes
    # Per map lane (rows of ``lane_geometry``), for nuPlan's metrics; empty arrays: an older caller gave none. Lyft
    # stores none of these: NaN / None for every lane, no intersections.
    lane_speed_limit: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) m/s, NaN where none
    lane_polygons: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (N,) shapely Polygon | None
    lane_roadblock: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (N,) str | None
    intersections: np.ndarray = field(default_factory=lambda: np.zeros(0, object))  # (K,) shapely Polygon
    intersection_ids: tuple[str, ...] = ()  # (K,)


def finite_difference_velocity(frame: np.ndarray, track: np.ndarray, xy: np.ndarray,
                               timestamp_ns: np.ndarray) -> np.ndarray:
    """World-frame velocity of each observation from its track's neighbouring observations.

    Central differences where a track is seen on both sides, one-sided at its ends, zero for a single
    sighting; robust to gaps because it divides by the actual time between the observations used.
    """
    n = len(frame)
    vel = np.zeros((n, 2), np.float64)
    if n == 0:
        return vel.astype(np.float32)
    order = np.lexsort((frame, track))
    t = timestamp_ns[frame[order]].astype(np.float64) * 1e-9
    p = xy[order]
    same_prev = np.concatenate([[False], track[order][1:] == track[order][:-1]])
    same_next = np.concatenate([track[order][:-1] == track[order][1:], [False]])
    prev = np.where(same_prev, np.arange(n) - 1, np.arange(n))
    nxt = np.where(same_next, np.arange(n) + 1, np.arange(n))
    dt = t[nxt] - t[prev]
    ok = dt > 0
    v = np.zeros((n, 2))
    v[ok] = (p[nxt[ok]] - p[prev[ok]]) / dt[ok, None]
    vel[order] = v
    return vel.astype(np.float32)


def resample_polyline(points: np.ndarray, count: int) -> np.ndarray:
    """``count`` points evenly spaced by arc length along a polyline (a single point is repeated)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 1:
        return np.repeat(points, count, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if s[-1] == 0:
        return np.repeat(points[:1], count, axis=0)
    t = np.linspace(0.0, s[-1], count)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


def frames_per_future_step(features: dict) -> int:
    """Stored frames between two target steps (10 Hz frames, 5 Hz targets: 2)."""
    return round(features["future_step_s"] * features["frame_rate_hz"])


def min_scene_frames(features: dict) -> int:
    """Frames a scene needs to give one sample with a full agent history and a full future."""
    return features["history_frames"] + features["future_steps"] * frames_per_future_step(features)

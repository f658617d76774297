"""``no_ego_at_fault_collisions``: the devkit's at-fault collision score.

Sources (motional/nuplan-devkit): ``EgoAtFaultCollisionStatistics``, ``find_new_collisions``,
``_get_collision_type`` and ``classify_at_fault_collisions`` in
nuplan/planning/metrics/evaluation_metrics/common/no_ego_at_fault_collisions.py; ``NuplanCollisionType``,
``ego_delta_v_collision`` and the track groups in nuplan/planning/metrics/utils/collision_utils.py;
``is_track_stopped`` / ``is_agent_behind`` in nuplan/planning/simulation/observation/idm/utils.py; thresholds from
nuplan/planning/script/config/common/simulation_metric/high_level/no_ego_at_fault_collisions_statistics.yaml.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import shapely

from modules.metrics.nuplan.routes import in_common_or_connected
from modules.metrics.nuplan.trace import (
    EgoTrace,
    MetricCategory,
    NuplanMap,
    ObjectTrace,
    box_polygons,
    boxes_collide,
    check_aligned,
    is_behind,
)

STOPPED_SPEED_MPS = 0.05  # _get_collision_type / is_track_stopped default: 5e-02 m/s counts as stopped
# no_ego_at_fault_collisions_statistics.yaml: allowed at-fault collisions per group before the score reaches 0
MAX_VIOLATIONS = {"vru": 0, "vehicle": 0, "object": 1}
MASS_KG = 2000.0  # ego_delta_v_collision's default ego and agent mass


class NuplanCollisionType(IntEnum):
    """The devkit's ``CollisionType`` (collision_utils.py), same values; named apart from l5kit's."""

    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_FRONT = 2
    ACTIVE_REAR = 3
    ACTIVE_LATERAL = 4


@dataclass(frozen=True)
class Collision:
    """A track's first collision with the ego."""

    frame: int
    track: int  # index into ObjectTrace
    track_id: str
    category: MetricCategory
    kind: NuplanCollisionType
    delta_v: float  # ego_delta_v_collision [m/s]
    at_fault: bool


@dataclass(frozen=True)
class CollisionResult:
    """Every first collision, the at-fault counts per group and the metric's score."""

    collisions: tuple[Collision, ...]
    at_fault_vru: int
    at_fault_vehicle: int
    at_fault_object: int
    score: float

    @property
    def at_fault_frames(self) -> np.ndarray:
        """Frames of at-fault collisions (``timestamps_at_fault_collisions``), used by the TTC rule."""
        return np.array(sorted({c.frame for c in self.collisions if c.at_fault}), dtype=np.int64)

    @property
    def num_at_fault(self) -> int:
        return self.at_fault_vru + self.at_fault_vehicle + self.at_fault_object


def first_collisions(ego: EgoTrace, objects: ObjectTrace) -> np.ndarray:
    """[A] frame of each track's first overlap with the ego's footprint, -1 if none (``find_new_collisions``: a
    track collides once; it is skipped at later frames). Overlap is the devkit's ``in_collision``."""
    check_aligned(ego, objects)
    t, a = objects.valid.shape
    hit = np.zeros((t, a), dtype=bool)
    if a:
        ego_boxes = np.broadcast_to(ego.boxes[:, None, :], (t, a, 5))
        hit[objects.valid] = boxes_collide(ego_boxes[objects.valid], objects.boxes[objects.valid])
    first = np.where(hit.any(axis=0), hit.argmax(axis=0), -1)
    return first


def collision_type(ego: EgoTrace, objects: ObjectTrace, frame: int, track: int) -> NuplanCollisionType:
    """``_get_collision_type``: stopped ego (speed <= 0.05 m/s), else stopped track (a static object, or an agent at
    <= 0.05 m/s), else rear (the track's centre more than 150 degrees off the ego's heading, seen from the rear
    axle), else front (the footprint's front edge FL-FR touches the track's box), else lateral."""
    if ego.speed[frame] <= STOPPED_SPEED_MPS:
        return NuplanCollisionType.STOPPED_EGO
    static = objects.category[track] is MetricCategory.STATIC
    if static or np.hypot(*objects.velocities[frame, track]) <= STOPPED_SPEED_MPS:
        return NuplanCollisionType.STOPPED_TRACK
    box = objects.boxes[frame, track]
    if bool(is_behind(ego.rear_axle[frame], box[:2])):
        return NuplanCollisionType.ACTIVE_REAR
    corners = ego.corners[frame]
    front = shapely.linestrings(corners[[0, 3]])
    if bool(shapely.intersects(front, box_polygons(box))):
        return NuplanCollisionType.ACTIVE_FRONT
    return NuplanCollisionType.ACTIVE_LATERAL


def delta_v(ego: EgoTrace, objects: ObjectTrace, frame: int, track: int) -> float:
    """``ego_delta_v_collision``: mass ratio 2000 / (2000 + 2000) times the law-of-cosines speed difference between
    the ego (rear-axle speed and heading) and the track (speed magnitude, 0 for static; box heading)."""
    v_ego = ego.speed[frame]
    static = objects.category[track] is MetricCategory.STATIC
    v_obj = 0.0 if static else float(np.hypot(*objects.velocities[frame, track]))
    cos_term = 2 * v_ego * v_obj * np.cos(ego.rear_axle[frame, 2] - objects.boxes[frame, track, 2])
    return float(MASS_KG / (MASS_KG + MASS_KG) * np.sqrt(max(v_ego**2 + v_obj**2 - cos_term, 0.0)))


def group_score(count: int, max_violations: int) -> float:
    """``EgoAtFaultCollisionStatistics._compute_collision_score``: max(0, 1 - count / (max_violations + 1))."""
    return max(0.0, 1.0 - count / (max_violations + 1))


def at_fault_collisions(ego: EgoTrace, objects: ObjectTrace, map_api: NuplanMap,
                        in_one_lane: np.ndarray | None = None) -> CollisionResult:
    """The whole ``no_ego_at_fault_collisions`` metric.

    Each track's first collision is classified (``collision_type``); ``classify_at_fault_collisions`` counts it as
    at fault when it is an active front collision or a collision with a stopped track, or a lateral collision at a
    frame where the ego's corners are not in common or connected lanes (across lanes, or partly / wholly off the
    lanes: ``routes.in_common_or_connected``, passable as ``in_one_lane`` [T]). Collisions while the ego is stopped
    and active rear collisions are never at fault. The score (``compute_score``) is 1 without at-fault collisions,
    else the product of ``group_score`` over VRUs (pedestrian, bicycle; 0 allowed), vehicles (0 allowed) and static
    objects (1 allowed): one at-fault collision with a VRU or a vehicle gives 0, the first with a static object 0.5,
    a second 0.
    """
    first = first_collisions(ego, objects)
    if in_one_lane is None:
        in_one_lane = in_common_or_connected(map_api, ego) if (first >= 0).any() else np.ones(ego.num_frames, bool)
    in_one_lane = np.asarray(in_one_lane, dtype=bool)
    if in_one_lane.shape != (ego.num_frames,):
        raise ValueError(f"in_one_lane must have shape {(ego.num_frames,)}, got {in_one_lane.shape}")
    collisions = []
    for track in np.flatnonzero(first >= 0):
        frame = int(first[track])
        kind = collision_type(ego, objects, frame, int(track))
        at_fault = kind in (NuplanCollisionType.ACTIVE_FRONT, NuplanCollisionType.STOPPED_TRACK) or (
            kind is NuplanCollisionType.ACTIVE_LATERAL and not in_one_lane[frame])
        collisions.append(Collision(frame, int(track), str(objects.track_ids[track]), objects.category[track], kind,
                                    delta_v(ego, objects, frame, int(track)), bool(at_fault)))
    collisions.sort(key=lambda c: (c.frame, c.track))
    fault = [c for c in collisions if c.at_fault]
    vru = sum(c.category in (MetricCategory.PEDESTRIAN, MetricCategory.BICYCLE) for c in fault)
    vehicle = sum(c.category is MetricCategory.VEHICLE for c in fault)
    static = sum(c.category is MetricCategory.STATIC for c in fault)
    if not fault:
        score = 1.0
    else:
        score = (group_score(vru, MAX_VIOLATIONS["vru"]) * group_score(vehicle, MAX_VIOLATIONS["vehicle"])
                 * group_score(static, MAX_VIOLATIONS["object"]))
    return CollisionResult(tuple(collisions), vru, vehicle, static, float(score))

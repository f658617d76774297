"""PDM-Closed's proposal scorer (``PDMScorer``, tuplan_garage/planning/simulation/planner/pdm_planner/scoring/
pdm_scorer.py): a CLS-like score of each simulated proposal against constant-velocity forecasts, batched over the
scenes [S] and their proposals [N] at times [T] 0.1 s apart.

``score_proposals``: multiplicative metrics (no at-fault collision, driving direction, drivable area) times the
weighted mean of progress (5), TTC (5) and comfort (2) (``WEIGHTED_METRICS_WEIGHTS``; PDM has no speed-limit term).
The rules are the nuPlan metrics' (modules/metrics/nuplan/), in the scorer's simplified form:

- ego areas (``_calculate_ego_area``): a corner in more than one lane polygon and no polygon holding all four corners
  is "multiple lanes"; a corner in no polygon is "non-drivable"; the centre in no on-route polygon is "oncoming".
- collisions (``_calculate_no_at_fault_collision``, ``get_collision_type`` in pdm_scorer_utils.py): per object, its
  first overlap decides; stopped ego (<= 0.05 m/s) or a rear collision is not at fault; a stopped track, a front
  collision, or a lateral one with the ego in multiple lanes or off the drivable area is: 0 for an agent, 0.5 for a
  static object.
- TTC (``_calculate_ttc``): the ego's box projected 0, 0.3, 0.6, 0.9 s ahead at its speed against the forecasts
  then; the first overlap per object decides, at fault when the object lies ahead, or when the ego is in multiple
  lanes, off the drivable area or in an intersection and the object is not behind; ego speeds below 5e-3 m/s skip.
- progress (``_calculate_progress``, ``_aggregate_scores``): centre progress along the centreline, clipped at 0, times
  the multiplicative score, divided by the best proposal's (all 1 where the best is under 0.1 m, 0 where multiplied
  by 0).
- comfort (``_calculate_is_comfortable``, pdm_comfort_metrics.py): the devkit's six filtered signals within bounds,
  with the rear axle's acceleration (no centre shift) and 0 lateral acceleration (the bicycle's).
- driving direction (``_calculate_driving_direction_compliance``): the longest stretch driven "oncoming", < 2 m: 1,
  < 6 m: 0.5, else 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from modules.metrics.boxes import box_corners_np
from modules.metrics.nuplan.collisions import STOPPED_SPEED_MPS
from modules.metrics.nuplan.comfort import signals_along, within_bounds
from modules.metrics.nuplan.direction import COMPLIANCE_M, VIOLATION_M
from modules.metrics.nuplan.trace import box_polygons, boxes_collide, is_ahead, is_behind

WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0}  # WEIGHTED_METRICS_WEIGHTS
PROGRESS_DISTANCE_THRESHOLD = 0.1  # m, below it every compliant proposal's progress scores 1
TTC_STOPPED_SPEED = 5e-3  # m/s, STOPPED_SPEED_THRESHOLD (ttc)
TTC_FUTURE_STEPS = (0, 3, 6, 9)  # np.arange(0, 10, 3): projections 0 .. 0.9 s ahead at 10 Hz
STATIC_COLLISION_SCORE = 0.5  # a non-agent object hit at fault
SEPARATION_MARGIN = 1e-6  # m, a gap this wide on a box's axis proves two boxes apart (rounding is ~1e-10 m)


@dataclass
class Scene:
    """What the scorer reads of one scene: object boxes [M, K, 5] forecast at each time index (M >= T + 9), whether
    each object is static [K] and stopped [K], the lane polygons near the ego [L] with on-route flags [L], the
    centreline, and an intersection test of points [n, 2]."""

    boxes: np.ndarray
    static: np.ndarray
    stopped: np.ndarray
    lanes: np.ndarray
    on_route: np.ndarray
    centreline: shapely.LineString
    in_intersection: object


@dataclass
class Scores:
    """Per proposal [N]: the multiplicative metrics, the weighted ones (progress normalised), the total, and the
    time index of the first at-fault collision (inf: none)."""

    no_collision: np.ndarray
    direction: np.ndarray
    drivable: np.ndarray
    progress: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    total: np.ndarray
    collision_index: np.ndarray


def aggregate(multiplicative: np.ndarray, raw_progress: np.ndarray, ttc: np.ndarray,
              comfort: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(total [N], normalised progress [N]) of ``_aggregate_scores`` from the multiplicative metrics [3, N], raw
    progress [N] m, TTC and comfort [N]."""
    multi = multiplicative.prod(axis=0)
    raw = raw_progress * multi
    if raw.max() > PROGRESS_DISTANCE_THRESHOLD:
        progress = raw / raw.max()
    else:
        progress = np.where(multi == 0.0, 0.0, 1.0)
    weighted = (WEIGHTS["progress"] * progress + WEIGHTS["ttc"] * ttc + WEIGHTS["comfort"] * comfort) \
        / sum(WEIGHTS.values())
    return multi * weighted, progress


def ego_areas(corners: np.ndarray, centre: np.ndarray, lanes: np.ndarray,
              on_route: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(multiple lanes, non-drivable, oncoming) [...] of footprints with corners [..., 4, 2] and centres [..., 2]."""
    shape = centre.shape[:-1]
    if not len(lanes):
        return np.zeros(shape, bool), np.ones(shape, bool), np.ones(shape, bool)
    inside = shapely.contains_xy(lanes[:, None], corners[..., 0].reshape(1, -1), corners[..., 1].reshape(1, -1))
    inside = inside.reshape(len(lanes), *shape, 4)  # [L, ..., 4]
    touched = inside.any(-1)
    multiple = (touched.sum(0) > 1) & ~inside.all(-1).any(0)
    nondrivable = inside.any(0).sum(-1) < 4
    centre_in = shapely.contains_xy(lanes[on_route, None], centre[..., 0].reshape(1, -1), centre[..., 1].reshape(1, -1))
    return multiple, nondrivable, ~centre_in.any(0).reshape(shape)


def _collide(ego: np.ndarray, objects: np.ndarray, candidate: np.ndarray | bool = True) -> np.ndarray:
    """``boxes_collide`` of ego boxes [N, ..., 1, 5] and objects [1, ..., K, 5] where ``candidate`` [N, ..., K]
    holds (False elsewhere), exactly, with fewer tests: the (time, object) pairs farther from every proposal's box
    than any radius pre-check allows (a bound about the proposals' mean centre) are skipped, and shapely (polygon
    building dominates the scorer) runs only on the pairs within the pre-check that no side of either box separates
    by more than ``SEPARATION_MARGIN``: a gap between the corner sets' projections on any axis proves them apart."""
    ego, objects = np.asarray(ego, dtype=np.float64), np.asarray(objects, dtype=np.float64)
    shape = np.broadcast_shapes(ego.shape, objects.shape)[:-1]
    out = np.zeros(shape, bool)
    size_e, size_o = np.hypot(ego[..., 3], ego[..., 4]), np.hypot(objects[..., 3], objects[..., 4])
    mean = ego[..., :2].mean(axis=0)  # [..., 1, 2]
    spread = np.hypot(*np.moveaxis(ego[..., :2] - mean, -1, 0)).max(axis=0)
    reach = np.hypot(*np.moveaxis(objects[0, ..., :2] - mean, -1, 0)) - spread  # <= every proposal's distance
    maybe = np.nonzero(reach < (size_e.max(axis=0) + size_o[0]) / 2.0 + SEPARATION_MARGIN)  # [..., K] indices
    if not len(maybe[0]):
        return out
    a, b = ego[(slice(None), *maybe[:-1], 0)], objects[(0, *maybe)][None]  # [N, M, 5], [1, M, 5]
    radius = (size_e[(slice(None), *maybe[:-1], 0)] + size_o[(0, *maybe)][None]) / 2.0  # boxes_collide's pre-check
    near = (np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]) < radius) & np.broadcast_to(candidate, shape)[
        (slice(None), *maybe)]
    n, m = np.nonzero(near)
    a, b = a[n, m], b[0, m]
    centre = a[:, None, :2]
    corners_a, corners_b = box_corners_np(*a.T) - centre, box_corners_np(*b.T) - centre  # [M, 4, 2]
    yaw = np.stack([a[:, 2], a[:, 2] + np.pi / 2, b[:, 2], b[:, 2] + np.pi / 2], -1)
    axes = np.stack([np.cos(yaw), np.sin(yaw)], -1).transpose(0, 2, 1)  # [M, 2, 4 axes]
    on_a, on_b = corners_a @ axes, corners_b @ axes  # [M, 4 corners, 4 axes]
    apart = (on_a.max(1) < on_b.min(1) - SEPARATION_MARGIN) | (on_b.max(1) < on_a.min(1) - SEPARATION_MARGIN)
    unresolved = ~apart.any(-1)
    n, m = n[unresolved], m[unresolved]
    out[(n, *(i[m] for i in maybe))] = boxes_collide(a[unresolved], b[unresolved])
    return out


def _first_hits(hit: np.ndarray) -> tuple[np.ndarray, ...]:
    """(proposal, time index, object) of each pair's first overlap, for ``hit`` [N, T', K]."""
    n, k = np.nonzero(hit.any(axis=1))
    return n, hit[n, :, k].argmax(axis=1), k


def collisions(boxes: np.ndarray, rear: np.ndarray, speed: np.ndarray, scene: Scene,
               off_lane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(no-collision score [N], first at-fault time index [N]) of ego boxes [N, T, 5] and rear-axle poses
    [N, T, 3]."""
    n_prop, steps = boxes.shape[:2]
    score, first = np.ones(n_prop), np.full(n_prop, np.inf)
    objects = scene.boxes[:steps]
    n, t, k = _first_hits(_collide(boxes[:, :, None], objects[None]))
    if not len(n):
        return score, first
    obj = objects[t, k]
    ego = boxes[n, t]
    front = shapely.intersects(shapely.linestrings(box_corners_np(*ego.T)[:, [0, 3]]), box_polygons(obj))
    stopped_ego = speed[n, t] <= STOPPED_SPEED_MPS
    behind = is_behind(rear[n, t], obj[:, :2])
    at_fault = ~stopped_ego & (scene.stopped[k] | (~behind & (front | off_lane[n, t])))
    value = np.where(scene.static[k], STATIC_COLLISION_SCORE, 0.0)
    np.minimum.at(score, n[at_fault], value[at_fault])
    np.minimum.at(first, n[at_fault], t[at_fault].astype(float))
    return score, first


def time_to_collision(boxes: np.ndarray, rear: np.ndarray, speed: np.ndarray, scene: Scene,
                      off_lane: np.ndarray) -> np.ndarray:
    """TTC score [N] (0 or 1) of ego boxes [N, T, 5]."""
    n_prop, steps = boxes.shape[:2]
    future = np.array(TTC_FUTURE_STEPS)
    shift = speed[..., None, None] * 0.1 * future[:, None] * np.stack([np.cos(rear[..., 2]), np.sin(rear[..., 2])],
                                                                     -1)[:, :, None]
    projected = np.concatenate([boxes[:, :, None, :2] + shift,
                                np.broadcast_to(boxes[:, :, None, 2:], (n_prop, steps, len(future), 3))], -1)
    at = np.arange(steps)[:, None] + future  # [T, F] forecast index
    hit = _collide(projected[..., None, :], scene.boxes[at][None], (speed >= TTC_STOPPED_SPEED)[..., None, None])
    n, tf, k = _first_hits(hit.reshape(n_prop, steps * len(future), -1))
    t = tf // len(future)
    centre = scene.boxes[at.reshape(-1)[tf], k, :2]
    origin = rear[n, t]
    risky = off_lane[n, t] | scene.in_intersection(origin[:, :2])
    at_fault = is_ahead(origin, centre) | (risky & ~is_behind(origin, centre))
    ttc = np.ones(n_prop)
    ttc[n[at_fault]] = 0.0
    return ttc


def direction_compliance(centre: np.ndarray, oncoming: np.ndarray) -> np.ndarray:
    """[N] 1 / 0.5 / 0 for the longest stretch [m] of centres [N, T, 2] driven while ``oncoming`` [N, T]."""
    step = np.zeros(oncoming.shape)
    step[:, 1:] = np.linalg.norm(np.diff(centre, axis=1), axis=-1)
    step[~oncoming] = 0.0
    run = np.concatenate([np.zeros((len(step), 1), int), np.cumsum(np.diff(oncoming, axis=1), axis=1)], axis=1)
    sums = np.zeros(step.shape)
    np.add.at(sums, (np.repeat(np.arange(len(step)), step.shape[1]), run.reshape(-1)), step.reshape(-1))
    worst = sums.max(axis=1)
    return np.where(worst < COMPLIANCE_M, 1.0, np.where(worst < VIOLATION_M, 0.5, 0.0))


def score_proposals(boxes: np.ndarray, rear: np.ndarray, speed: np.ndarray, accel: np.ndarray, dt: float,
                    scene: Scene) -> Scores:
    """Scores of one scene's proposals: ego boxes [N, T, 5] (centre), rear-axle poses [N, T, 3], speeds and
    longitudinal accelerations [N, T]."""
    corners = box_corners_np(*np.moveaxis(boxes, -1, 0))
    multiple, nondrivable, oncoming = ego_areas(corners, boxes[..., :2], scene.lanes, scene.on_route)
    off_lane = multiple | nondrivable
    no_collision, first = collisions(boxes, rear, speed, scene, off_lane)
    direction = direction_compliance(boxes[..., :2], oncoming)
    drivable = np.where(nondrivable.any(axis=1), 0.0, 1.0)
    along = shapely.line_locate_point(scene.centreline, shapely.points(boxes[:, [0, -1], :2]))
    raw = np.clip(along[:, 1] - along[:, 0], 0.0, None)
    ttc = time_to_collision(boxes, rear, speed, scene, off_lane)
    times = dt * np.arange(boxes.shape[1])
    signals = signals_along(times, accel, np.zeros_like(accel), np.abs(accel), rear[..., 2])
    comfort = np.all(np.stack(list(within_bounds(signals).values())), axis=0).astype(float)
    total, progress = aggregate(np.stack([no_collision, direction, drivable]), raw, ttc, comfort)
    return Scores(no_collision, direction, drivable, progress, ttc, comfort, total, first)

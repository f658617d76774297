"""``time_to_collision_within_bound``: the devkit's constant-velocity time to collision, bounded below by 0.95 s.

Sources: ``TimeToCollisionStatistics.compute``, ``compute_time_to_collision``,
``extract_tracks_info_excluding_collided_tracks``, ``_get_ego_tracks_displacement_info``, ``_get_relevant_tracks``,
``_get_elongated_box_length`` and ``_compute_time_to_collision_at_timestamp`` in
nuplan/planning/metrics/evaluation_metrics/common/time_to_collision_within_bound.py; thresholds from
nuplan/planning/script/config/common/simulation_metric/high_level/time_to_collision_within_bound_statistics.yaml.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modules.metrics.nuplan.collisions import CollisionResult
from modules.metrics.nuplan.trace import (
    EgoTrace,
    NuplanMap,
    ObjectTrace,
    boxes_collide,
    check_aligned,
    is_ahead,
    is_behind,
)

TIME_STEP_S = 0.1  # time_step_size
HORIZON_S = 3.0  # time_horizon
LEAST_MIN_TTC_S = 0.95  # least_min_ttc: every frame's TTC must exceed 0.95 s
STOPPED_SPEED_MPS = 5e-3  # compute_time_to_collision's stopped_speed_threshold default (not the 5e-2 of collisions)


@dataclass(frozen=True)
class TTCResult:
    ttc: np.ndarray  # [T] seconds; inf where not computed or nothing found within the horizon
    min_ttc: float
    score: float


def considered_tracks(ego: EgoTrace, objects: ObjectTrace, collisions: CollisionResult, in_one_lane: np.ndarray,
                      in_intersection: np.ndarray) -> np.ndarray:
    """[T, A] the tracks the TTC looks at (``extract_tracks_info_excluding_collided_tracks``): valid, not in a
    collision with the ego at this frame or before (every collision, at fault or not), and either ahead of the ego
    (centre within 30 degrees of its heading from the rear axle) or, when the ego is across lanes / off the lanes or
    its rear axle is in an intersection, anywhere not behind it (more than 150 degrees off)."""
    t, a = objects.valid.shape
    keep = objects.valid.copy()
    for c in collisions.collisions:
        keep[c.frame:, c.track] = False
    origin = np.broadcast_to(ego.rear_axle[:, None, :], (t, a, 3))
    centres = objects.boxes[..., :2]
    ahead = is_ahead(origin, centres)
    lateral_ok = (~in_one_lane | in_intersection)[:, None] & ~is_behind(origin, centres)
    return keep & (ahead | lateral_ok)


def _ttc_at_frame(ego_box: np.ndarray, ego_speed: float, boxes: np.ndarray, speeds: np.ndarray, step_s: float,
                  horizon_s: float) -> float:
    """``_compute_time_to_collision_at_timestamp`` past its early exits: ego and tracks move at constant speed along
    their headings (the ego from its centre); tracks whose swept box over the horizon (``_get_elongated_box_length``:
    length + distance covered, centred half-way) meets the ego's swept box are projected at t = 0.1, 0.2, ...
    (``np.arange(step, horizon, step)``, so up to 2.9 s) and the first t with an overlap is returned; inf if none."""
    n_steps = horizon_s / step_s
    ego_d = np.array([np.cos(ego_box[2]), np.sin(ego_box[2])]) * ego_speed * step_s
    tr_d = np.stack([np.cos(boxes[:, 2]), np.sin(boxes[:, 2])], axis=1) * speeds[:, None] * step_s

    def swept(box: np.ndarray, d: np.ndarray) -> np.ndarray:
        out = box.copy()
        out[..., :2] += n_steps / 2 * d
        out[..., 3] += np.hypot(d[..., 0] * n_steps, d[..., 1] * n_steps)
        return out

    relevant = boxes_collide(swept(ego_box, ego_d)[None], swept(boxes, tr_d))
    if not relevant.any():
        return np.inf
    times = np.arange(step_s, horizon_s, step_s)
    k = np.arange(1, len(times) + 1)[:, None]
    ego_proj = np.broadcast_to(ego_box, (len(times), 5)).copy()
    ego_proj[:, :2] += k * ego_d
    tr = boxes[relevant]
    tr_proj = np.broadcast_to(tr, (len(times), *tr.shape)).copy()
    tr_proj[..., :2] += k[..., None] * tr_d[relevant][None]
    hit = boxes_collide(ego_proj[:, None, :], tr_proj).any(axis=1)
    return float(times[hit.argmax()]) if hit.any() else np.inf


def time_to_collision(ego: EgoTrace, objects: ObjectTrace, map_api: NuplanMap, collisions: CollisionResult,
                      in_one_lane: np.ndarray, step_s: float = TIME_STEP_S, horizon_s: float = HORIZON_S,
                      least_min_ttc_s: float = LEAST_MIN_TTC_S) -> TTCResult:
    """TTC per frame and the metric's score: 1 when every frame's TTC exceeds 0.95 s, else 0.

    A frame with an at-fault collision (``collisions.at_fault_frames``) has TTC 0. Otherwise a frame keeps inf when
    no track is considered (``considered_tracks``) or the ego is stopped (speed <= 5e-3 m/s), and else takes
    ``_ttc_at_frame`` (objects move at their speed magnitude along their box heading; static objects at 0).
    ``in_one_lane`` [T] is ``routes.in_common_or_connected``.
    """
    check_aligned(ego, objects)
    in_one_lane = np.asarray(in_one_lane, dtype=bool)
    if in_one_lane.shape != (ego.num_frames,):
        raise ValueError(f"in_one_lane must have shape {(ego.num_frames,)}, got {in_one_lane.shape}")
    in_inter = np.asarray(map_api.in_intersection(ego.rear_axle[:, :2]), dtype=bool)
    keep = considered_tracks(ego, objects, collisions, in_one_lane, in_inter)
    ttc = np.full(ego.num_frames, np.inf)
    ttc[collisions.at_fault_frames] = 0.0
    speeds = objects.speed
    ego_boxes, ego_speed = ego.boxes, ego.speed
    for t in range(ego.num_frames):
        if ttc[t] == 0.0 or not keep[t].any() or ego_speed[t] <= STOPPED_SPEED_MPS:
            continue
        ttc[t] = _ttc_at_frame(ego_boxes[t], float(ego_speed[t]), objects.boxes[t, keep[t]], speeds[t, keep[t]],
                               step_s, horizon_s)
    score = 1.0 if bool(np.all(least_min_ttc_s < ttc)) else 0.0
    return TTCResult(ttc, float(ttc.min()), score)

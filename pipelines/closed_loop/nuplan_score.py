"""nuPlan's closed-loop score of closed-loop rollouts: per scene, the devkit's CLS sub-metrics and score
(``modules.metrics.nuplan.aggregate.scenario_metrics``, docs/nuplan-metrics.md) of the simulated ego against the
log's (the expert), with the other agents as the rollout moved them and the scene's static objects.

What goes in, built here from the ``Rollout`` and the scene arrays (nothing is added to the simulator):

- the ego (``EgoTrace``): the rollout's poses are the rear axle (nuPlan's pose, ``EgoFootprint.centre_offset`` behind
  the box centre), on the evaluated frames ``start .. end - 1`` (the devkit scores its simulation history, from the
  scenario's first iteration to its last). Velocity and acceleration are central differences (``np.gradient``) of
  the rear axle's positions over the scene's frames from 0 (the logged history included, so the first evaluated
  frame has a two-sided difference), rotated into the ego frame; yaw rate and yaw acceleration likewise from the
  unwrapped heading. The expert is the log's poses through the same code, so both see the same differencing.
- the objects (``ObjectTrace``): the rollout's agent boxes (logged, or reactive) per track slot, with world
  velocities from central differences of their positions over ``time_s`` (one-sided next to a gap, 0 for a single
  sighting), categories vehicle / pedestrian / bicycle from the rollout's ``agent_category``; plus the scene's
  static objects (``SceneArrays.static_*``: traffic cone, barrier, czone sign, generic object).
- the map (``ShapelyMap``): every lane and connector of the shards' map (``MapArrays``: polygon, centre line as the
  baseline, roadblock, speed limit, successors of the lane graph; a lane id ``connector_*`` is a connector), the
  release's drivable area (``DrivableArea``, the devkit's DRIVABLE_AREA layers) and the intersections.

Fallbacks (each reported once per evaluation in one line, never a traceback): a scene whose expert is in no lane
at any frame has no route, and ``ego_progress_along_expert_route`` is 1 (the devkit's); a scene in whose lanes no
speed limit is known scores ``speed_limit_compliance`` 1 (frames without a limit count as no overspeed); a scene with
fewer than 4 evaluated frames cannot be filtered for comfort and gets no score (NaN in every column).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString

from core.errors import InputError
from core.scene import Category, MapArrays, SceneArrays
from modules.metrics.nuplan.aggregate import scenario_metrics
from modules.metrics.nuplan.progress import expert_route_blocks
from modules.metrics.nuplan.speed_limit import lane_speed_limit
from modules.metrics.nuplan.trace import EgoTrace, MapLane, ObjectTrace, ShapelyMap
from pipelines.closed_loop.footprint import EgoFootprint

# per_scene.csv / report column -> the devkit metric it is (scenario_metrics' keys). The first four multiply the
# score, the others are its weighted average (5 progress, 5 TTC, 4 speed limit, 2 comfort).
SUB_METRICS = {
    "nuplan_no_at_fault_collisions": "no_ego_at_fault_collisions",
    "nuplan_drivable_area_compliance": "drivable_area_compliance",
    "nuplan_driving_direction_compliance": "driving_direction_compliance",
    "nuplan_making_progress": "ego_is_making_progress",
    "nuplan_progress": "ego_progress_along_expert_route",
    "nuplan_ttc": "time_to_collision_within_bound",
    "nuplan_speed_limit": "speed_limit_compliance",
    "nuplan_comfort": "ego_is_comfortable",
}
# statistics beside them in per_scene.csv (not averaged into the report)
EXTRAS = {
    "nuplan_at_fault_collisions": "number_of_at_fault_collisions",
    "nuplan_ego_progress_m": "ego_progress_m",
    "nuplan_expert_progress_m": "expert_progress_m",
}
SCORE_COLUMN = "nuplan_score"
COLUMNS = (SCORE_COLUMN, *SUB_METRICS, *EXTRAS)
MIN_FRAMES = 4  # the comfort filters' degree-3 fit (modules/metrics/nuplan/comfort.py)

AGENT_NAMES = {Category.VEHICLE: "vehicle", Category.PEDESTRIAN: "pedestrian", Category.CYCLIST: "bicycle"}
STATIC_NAMES = {Category.TRAFFIC_CONE: "traffic_cone", Category.BARRIER: "barrier",
                Category.CZONE_SIGN: "czone_sign", Category.GENERIC_OBJECT: "generic_object"}
CONNECTOR_PREFIX = "connector_"  # pipelines/datasets/nuplan/map_reader.py: connector_id

FALLBACKS = {
    "no_route": "its expert (the log) is in no lane or connector at any frame, so it has no route: "
                "ego_progress_along_expert_route scores 1 and ego_is_making_progress 1 (the devkit's fallback)",
    "no_speed_limit": "none of the lanes its ego drives in has a speed limit: speed_limit_compliance scores 1 "
                      "(frames without a limit count as no overspeed, as in the devkit)",
    "too_short": f"it has fewer than {MIN_FRAMES} evaluated frames, too few for the comfort filters: no nuPlan score "
                 "(NaN)",
}


def require_polygons(maps: Mapping[str, MapArrays], map_ids: Sequence[str]) -> None:
    """An InputError unless every map of ``map_ids`` is in ``maps`` and holds lane polygons (nuPlan shards of schema
    3; Lyft's hold none)."""
    for m in sorted(set(map_ids)):
        if m not in maps:
            raise InputError(f"map {m} is not in the shards' maps ({', '.join(sorted(maps)) or 'none'})")
        polygons = maps[m].lane_polygons
        if len(polygons) == 0 or all(p is None for p in polygons):
            raise InputError(f"map {m}: the shards hold no lane polygons (Lyft has none; nuPlan shards need schema "
                             "3, docs/shards.md), which nuPlan's score needs: set simulation.nuplan_score=false")


def fallback_warnings(fallbacks: Mapping[str, Sequence[str]], num_scenes: int | None = None) -> list[str]:
    """One line per fallback taken (``NuplanScorer.fallbacks``, or several ranks' merged by ``merge_fallbacks``):
    how many scenes took it, the first of them, and what it means."""
    out = []
    for kind, scenes in sorted(fallbacks.items()):
        if scenes:
            of = "" if num_scenes is None else f" of {num_scenes}"
            out.append(f"nuPlan score: {len(scenes)}{of} scenes (first: {sorted(scenes)[0]}): {FALLBACKS[kind]}")
    return out


def merge_fallbacks(parts: Sequence[Mapping[str, Sequence[str]]]) -> dict[str, list[str]]:
    """The fallbacks of several scorers (DDP ranks), each scene once."""
    kinds = sorted({k for part in parts for k in part})
    return {k: sorted({s for part in parts for s in part.get(k, ())}) for k in kinds}


def shapely_map(arrays: MapArrays, drivable_area: shapely.Geometry | None = None, map_id: str = "") -> ShapelyMap:
    """The metrics' map of one shards map: a ``MapLane`` per lane or connector with a polygon (baseline: its stored
    centre line; roadblock: its roadblock id, lanes' and connectors' kept apart as the devkit's ROADBLOCK and
    ROADBLOCK_CONNECTOR layers are; a lane without one is its own roadblock; speed limit: None where NaN;
    successors: the lane graph's, to lanes with a polygon), the drivable area and the union of the intersections.
    Shards without lane polygons (Lyft, or nuPlan before schema 3) are an InputError."""
    require_polygons({map_id: arrays}, [map_id])
    polygons = arrays.lane_polygons
    ids = [None] * len(arrays.lane_index)
    for lane_id, row in arrays.lane_index.items():
        ids[row] = lane_id
    kept = {row for row, p in enumerate(polygons) if p is not None}
    successors: dict[int, list[str]] = {row: [] for row in kept}
    for relation, src, dst in arrays.lane_links:
        if relation == 0 and src in kept and dst in kept:  # pipelines/lane_graph.py RELATIONS[0]: successor
            successors[int(src)].append(ids[dst])
    lanes = []
    for row in sorted(kept):
        lane_id = ids[row]
        connector = lane_id.startswith(CONNECTOR_PREFIX)
        roadblock = arrays.lane_roadblock[row] if len(arrays.lane_roadblock) else None
        roadblock = (f"lane:{lane_id}" if roadblock is None
                     else f"{'roadblock_connector' if connector else 'roadblock'}:{roadblock}")
        limit = float(arrays.lane_speed_limit[row]) if len(arrays.lane_speed_limit) else float("nan")
        lanes.append(MapLane(lane_id, polygons[row], LineString(arrays.lane_geometry[row, :, :2]), roadblock,
                             limit if np.isfinite(limit) else None, tuple(dict.fromkeys(successors[row])),
                             connector))
    intersections = [p for p in arrays.intersections if p is not None]
    return ShapelyMap(lanes, drivable_area, intersections=shapely.union_all(intersections) if intersections else None)


def _gradient(values: np.ndarray, times: np.ndarray) -> np.ndarray:
    """d values / dt along axis 0 (central differences, one-sided at the ends); 0 for a single frame."""
    if len(times) < 2:
        return np.zeros_like(values)
    return np.gradient(values, times, axis=0)


def ego_trace(times: np.ndarray, rear_axle: np.ndarray, footprint: EgoFootprint, frames: slice) -> EgoTrace:
    """The ``EgoTrace`` of rear-axle poses [F, 3] at ``times`` [F] (all of a scene's frames from 0), cut to
    ``frames``: velocity and acceleration in the ego frame from central differences of the positions, yaw rate and
    yaw acceleration from the unwrapped heading (see the module docstring)."""
    heading = np.unwrap(rear_axle[:, 2])
    velocity = _gradient(rear_axle[:, :2], times)
    acceleration = _gradient(velocity, times)
    yaw_rate = _gradient(heading, times)
    yaw_acceleration = _gradient(yaw_rate, times)
    c, s = np.cos(rear_axle[:, 2]), np.sin(rear_axle[:, 2])

    def body(v: np.ndarray) -> np.ndarray:
        return np.column_stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]])

    return EgoTrace(times[frames], rear_axle[frames], body(velocity)[frames], body(acceleration)[frames],
                    footprint.length, footprint.width, footprint.centre_offset, yaw_rate=yaw_rate[frames],
                    yaw_acceleration=yaw_acceleration[frames])


def track_velocities(xy: np.ndarray, valid: np.ndarray, times: np.ndarray) -> np.ndarray:
    """World velocities [F, A, 2] of tracks observed at positions [F, A, 2] where ``valid`` [F, A]: central
    differences where the frames on both sides hold the track, one-sided where only one does, 0 otherwise (as the
    shards' ``finite_difference_velocity`` does over a track's observations, here over consecutive frames)."""
    frames = len(times)
    has_prev = np.zeros_like(valid)
    has_prev[1:] = valid[1:] & valid[:-1]
    has_next = np.zeros_like(valid)
    has_next[:-1] = valid[:-1] & valid[1:]
    index = np.arange(frames)[:, None]
    lo, hi = index - has_prev, index + has_next
    cols = np.arange(valid.shape[1])[None]
    dt = times[hi] - times[lo]
    ok = valid & (dt > 0)
    out = np.zeros(xy.shape)
    out[ok] = (xy[hi, cols] - xy[lo, cols])[ok] / dt[ok][:, None]
    return out


def object_trace(boxes: np.ndarray, valid: np.ndarray, category: np.ndarray, times: np.ndarray,
                 scene: SceneArrays | None, frames: slice) -> ObjectTrace:
    """The ``ObjectTrace`` of a scene's agents (boxes [F, A, 5], valid [F, A], categories [F, A] of the rollout's
    slots over the scene's frames from 0) and its static objects, cut to ``frames``. Slots never valid there are
    left out."""
    velocity = track_velocities(boxes[..., :2], valid, times)
    seen = valid[frames].any(axis=0)
    slots = np.flatnonzero(seen)
    names = []
    for k in slots:
        values = category[:, k][valid[:, k]]
        names.append(AGENT_NAMES.get(Category(int(values.max())), "vehicle") if len(values) else "vehicle")
    out_boxes, out_vel = [boxes[frames][:, slots]], [velocity[frames][:, slots]]
    out_valid = [valid[frames][:, slots]]
    ids = [f"agent_{k}" for k in slots]
    if scene is not None and len(scene.static_frame):
        n = len(times)
        tracks, column = np.unique(scene.static_track, return_inverse=True)
        rows = scene.static_frame < n
        s_boxes = np.zeros((n, len(tracks), 5))
        s_valid = np.zeros((n, len(tracks)), bool)
        f, col = scene.static_frame[rows], column[rows]
        s_boxes[f, col] = np.column_stack([scene.static_xy[rows], scene.static_yaw[rows],
                                           scene.static_extent[rows]])
        s_valid[f, col] = True
        s_seen = np.flatnonzero(s_valid[frames].any(axis=0))
        s_category = np.zeros(len(tracks), np.int64)
        s_category[column] = scene.static_category
        out_boxes.append(s_boxes[frames][:, s_seen])
        out_vel.append(np.zeros((len(out_boxes[-1]), len(s_seen), 2)))
        out_valid.append(s_valid[frames][:, s_seen])
        ids += [f"static_{tracks[j]}" for j in s_seen]
        names += [STATIC_NAMES[Category(int(s_category[j]))] for j in s_seen]
    return ObjectTrace(np.concatenate(out_boxes, axis=1), np.concatenate(out_vel, axis=1),
                       np.concatenate(out_valid, axis=1), ids, names)


def _has_speed_limit(map_api: ShapelyMap, centres: np.ndarray) -> bool:
    """Whether some lane the centres lie in (every 5th frame) has a known limit (``lane_speed_limit``'s rule)."""
    for xy in centres[::5]:
        objs = map_api.route_objects_at(xy)
        if objs and lane_speed_limit(map_api, objs) is not None:
            return True
    return False


@dataclass
class NuplanScorer:
    """nuPlan's score of every scene of a rollout (``score``), with one map per map id; ``fallbacks`` records, by
    kind (``FALLBACKS``), the scenes that took a documented fallback, and ``warn`` is called once per kind."""

    maps: Mapping[str, ShapelyMap]
    footprint: EgoFootprint
    warn: Callable[[str], None] = field(default=lambda line: print(f"warning: {line}", file=sys.stderr))
    fallbacks: dict[str, list[str]] = field(default_factory=dict)

    @classmethod
    def from_maps(cls, maps: Mapping[str, MapArrays], drivable: Mapping[str, shapely.Geometry | None],
                  footprint: EgoFootprint, map_ids: Sequence[str], **kwargs) -> NuplanScorer:
        """The scorer of the maps ``map_ids`` (``shapely_map`` of each, with its drivable area)."""
        require_polygons(maps, map_ids)
        return cls({m: shapely_map(maps[m], drivable.get(m), m) for m in sorted(set(map_ids))}, footprint, **kwargs)

    def _fallback(self, kind: str, scene_id: str) -> None:
        scenes = self.fallbacks.setdefault(kind, [])
        if not scenes:
            self.warn(f"nuPlan score: scene {scene_id}: {FALLBACKS[kind]} (reported once; report.json's warnings "
                      "count the scenes)")
        if scene_id not in scenes:
            scenes.append(scene_id)

    def summary_warnings(self, num_scenes: int | None = None) -> list[str]:
        """``fallback_warnings`` of this scorer."""
        return fallback_warnings(self.fallbacks, num_scenes)

    def scene(self, scene_id: str, map_id: str, times: np.ndarray, sim_pose: np.ndarray, log_pose: np.ndarray,
              boxes: np.ndarray, valid: np.ndarray, category: np.ndarray, arrays: SceneArrays | None,
              start: int, end: int) -> dict[str, float]:
        """The columns (``COLUMNS``) of one scene: its arrays over frames 0 .. end - 1, scored on start .. end - 1."""
        if end - start < MIN_FRAMES:
            self._fallback("too_short", scene_id)
            return dict.fromkeys(COLUMNS, float("nan"))
        map_api = self.maps[map_id]
        frames = slice(start, end)
        times, sim_pose, log_pose = times[:end], sim_pose[:end], log_pose[:end]
        ego = ego_trace(times, sim_pose, self.footprint, frames)
        expert = ego_trace(times, log_pose, self.footprint, frames)
        objects = object_trace(boxes[:end], valid[:end], category[:end], times, arrays, frames)
        values = scenario_metrics(ego, objects, expert, map_api)
        if values["expert_progress_m"] == 0.0 and not expert_route_blocks(map_api, expert.center[:, :2]):
            self._fallback("no_route", scene_id)
        if values["speed_limit_compliance"] == 1.0 and not _has_speed_limit(map_api, ego.center[:, :2]):
            self._fallback("no_speed_limit", scene_id)
        out = {SCORE_COLUMN: values["score"]}
        out.update({column: values[name] for column, name in {**SUB_METRICS, **EXTRAS}.items()})
        return {k: float(v) for k, v in out.items()}

    def score(self, rollout, scenes: Sequence) -> dict[str, np.ndarray]:
        """Per-scene columns [B] of a rollout whose scenes are ``scenes`` (``EvalScene``s, the rollout's order)."""
        if [s.scene_id for s in scenes] != list(rollout.scene_ids):
            raise ValueError("the scenes are not the rollout's (scene ids differ)")
        if rollout.agent_category is None:
            raise ValueError("nuPlan's score needs the rollout's agent_category")
        rows = []
        for b, s in enumerate(scenes):
            rows.append(self.scene(s.scene_id, s.map_id, rollout.time_s[b], rollout.sim_pose[b], rollout.log_pose[b],
                                   rollout.agent_boxes[b], rollout.agent_valid[b], rollout.agent_category[b],
                                   s.arrays, s.start, s.end))
        return {column: np.array([r[column] for r in rows]) for column in COLUMNS}

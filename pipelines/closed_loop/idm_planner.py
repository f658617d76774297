"""The nuPlan devkit's IDM planner as a closed-loop policy (``policy=idm``): the reference planner nuPlan papers
compare against. It follows the route's lane centreline (pipelines/closed_loop/lane_route.py) at an Intelligent
Driver Model speed, stopping behind the leading object and at red lights.

Per plan, as ``AbstractIDMPlanner._get_planned_trajectory`` (nuplan/planning/simulation/planner/
abstract_idm_planner.py): the ego's progress is its centre projected onto the path; then, for each of the
``planned_trajectory_samples`` samples ``planned_trajectory_sample_interval`` apart, the leading object
(``_get_leading_object``) is the object nearest the ego's footprint among those intersecting the expanded path (the
path from the ego's progress over ``target velocity x horizon``, buffered by half the ego's width with square caps,
with the footprint: ``_get_expanded_ego_path``), and the IDM (``IDMPolicy.solve_forward_euler_idm_policy``,
observation/idm/idm_policy.py) advances progress and speed by one forward-Euler step. The objects
(``_construct_occupancy_map``) are the agents and static objects within ``occupancy_map_radius`` of the ego's centre
at the planning frame, boxes as logged and never propagated; red lights (``_annotate_occupancy_map``) are the
polygons of the red lanes / connectors among the route's candidate edges. A leader is an agent at its speed
projected on the ego's heading (``_get_leading_idm_agent``), a static object or a red light at 0
(``_get_red_light_leading_idm_state``), or, with none, the path's end with the ego's half length as its rear
(``_get_free_road_leading_idm_state``). The target speed is fixed once per scene (``IDMPlanner._initialize_ego_path``):
the starting lane's speed limit, else ``target_velocity``, raised to the ego's speed if that is higher.

The plan is the samples' poses (the path's, at the clamped progress) in the world frame, in the dataset's pose
convention (nuPlan's rear axle lies ``centre_offset`` behind the centre the path carries), with their velocities
along the heading as ``Plan.kinematics``: the simulator executes the first 0.1 s by interpolating pose and velocity
from the current state, as the devkit's perfect-tracking controller interpolates its trajectory (from the state
projected onto the path there, so the ego snaps onto the centreline where here it converges over a few frames).

What it sees differs from the devkit's in one way: the objects are the scenes' logged ones at frame t (reactive
agents are not seen where they left their logged positions). Maps without polygons (Lyft) get lane polygons from
their boundaries (``lane_route.planner_map``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import shapely

from core.errors import InputError
from core.geometry import to_world
from core.scene import MapArrays
from modules.metrics.nuplan.trace import box_polygons
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.lane_map import RED, LaneMap
from pipelines.closed_loop.lane_route import FALLBACKS, lane_path
from pipelines.closed_loop.policy import Plan
from pipelines.closed_loop.scenes import EvalScene

log = logging.getLogger(__name__)

ACCELERATION_EXPONENT = 4  # IDMPolicy.idm_model's (observation/idm/idm_policy.py)


@dataclass(frozen=True)
class IDMPlannerConfig:
    """The devkit's IDM planner parameters, its defaults (nuplan/planning/script/config/simulation/planner/
    idm_planner.yaml)."""

    target_velocity: float = 10.0  # m/s, desired velocity in free traffic (and where the lane has no limit)
    min_gap_to_lead_agent: float = 1.0  # m
    headway_time: float = 1.5  # s
    accel_max: float = 1.0  # m/s^2
    decel_max: float = 3.0  # m/s^2, positive
    planned_trajectory_samples: int = 16
    planned_trajectory_sample_interval: float = 0.5  # s
    occupancy_map_radius: float = 40.0  # m, objects considered around the ego's centre


class IDMParameters(Protocol):
    """What the IDM formula reads of a config: the planner's (``IDMPlannerConfig``) or the lane-graph agents'
    (pipelines/closed_loop/idm_agents.py ``IDMAgentsConfig``)."""

    min_gap_to_lead_agent: float
    headway_time: float
    accel_max: float
    decel_max: float


def idm_model_acceleration(v: np.ndarray, v_lead: np.ndarray, gap: np.ndarray, target: np.ndarray,
                           cfg: IDMParameters, exponent: float = ACCELERATION_EXPONENT) -> np.ndarray:
    """``IDMPolicy.idm_model``'s dv/dt: a_max (1 - (v / v0)^delta - (s* / s)^2), s* = s0 + v T + v (v - v_lead) /
    (2 sqrt(a_max b)), s = max(gap, s0); ``gap`` = the leader's progress ahead less its rear length. The devkit's
    delta is 4; PDM-Closed's ``BatchIDMPolicy.propagate`` uses 10."""
    s_star = (cfg.min_gap_to_lead_agent + v * cfg.headway_time
              + v * (v - v_lead) / (2 * np.sqrt(cfg.accel_max * cfg.decel_max)))
    s_alpha = np.maximum(gap, cfg.min_gap_to_lead_agent)
    return cfg.accel_max * (1 - (v / target) ** exponent - (s_star / s_alpha) ** 2)


class IDMPlannerPolicy:
    """The devkit's IDM planner over a batch of scenes (see the module docstring); ``maps`` are the shards' maps by
    map id, ``footprint`` the ego's box."""

    deterministic = True
    scene_inputs = False

    def __init__(self, maps: Mapping[str, MapArrays], footprint: EgoFootprint,
                 cfg: IDMPlannerConfig = IDMPlannerConfig()) -> None:
        self.arrays, self.footprint, self.cfg = maps, footprint, cfg
        self.maps: dict[str, LaneMap] = {}
        self.fallbacks: dict[str, list[str]] = {}  # kind (lane_route.FALLBACKS) -> the scenes that took it

    def _map(self, map_id: str) -> LaneMap:
        if map_id not in self.maps:
            if map_id not in self.arrays:
                raise InputError(f"map {map_id} is not in the shards' maps ({', '.join(sorted(self.arrays))})")
            self.maps[map_id] = LaneMap.build(self.arrays[map_id], map_id)
        return self.maps[map_id]

    def _centres(self, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Footprint centres [..., 2] of poses (the rear axle on nuPlan)."""
        return xy + self.footprint.centre_offset * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        """Every scene's path from its logged pose at the simulation's start (the devkit's first planning call),
        its target speed and its lights' lane ids."""
        fp = self.footprint
        self.scenes, self.map_apis, self.paths, self.light_ids = scenes, [], [], []
        target = []
        for s in scenes:
            m, a = self._map(s.map_id), s.arrays
            centres = self._centres(a.ego_xy, a.ego_yaw)
            box = np.array([*centres[s.start], a.ego_yaw[s.start], fp.length, fp.width])
            path = lane_path(m.map_api, a.route_roadblocks, box, centres, self.cfg.target_velocity)
            self._report(s.scene_id, path.fallbacks)
            self.map_apis.append(m.map_api)
            self.paths.append(path)
            self.light_ids.append(m.scene_lane_ids(s))
            target.append(max(path.speed_limit[0], float(np.hypot(*a.ego_kinematics[s.start, :2]))))
        self.target = np.array(target)
        self.lines = np.array([shapely.LineString(p.xy) for p in self.paths], object)
        self.end = np.array([p.arc[-1] for p in self.paths])
        self.second_last = np.array([p.arc[-2] for p in self.paths])
        self.offset = np.concatenate([[0.0], np.cumsum(self.end + 1.0)[:-1]])
        self.point_scene = np.repeat(np.arange(len(scenes)), [len(p.arc) for p in self.paths])
        self.local_arc = np.concatenate([p.arc for p in self.paths])
        self.flat_arc = self.local_arc + self.offset[self.point_scene]
        self.flat = np.concatenate([np.column_stack([p.xy, p.heading]) for p in self.paths])
        self.last = np.array([s.end - 1 for s in scenes])

    def _report(self, scene_id: str, kinds: tuple[str, ...]) -> None:
        """One warning line for a scene taking a fallback no scene took before (each kind once per evaluation)."""
        new = [k for k in kinds if k not in self.fallbacks]
        for kind in kinds:
            self.fallbacks.setdefault(kind, []).append(scene_id)
        if new:
            log.warning("IDM planner: scene %s: %s (each reported once)", scene_id,
                        "; ".join(FALLBACKS[k] for k in new))

    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        pass

    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        cfg = self.cfg
        state = inputs["ego_state0"].astype(np.float64)  # x, y, psi (step frame), v_x, v_y (body), yaw rate, ...
        pose = to_world(state[:, None, :3], inputs["origin"], inputs["heading"])[:, 0]
        footprint = np.column_stack([self._centres(pose[:, :2], pose[:, 2]), pose[:, 2]])
        owner, polygons, speed = self._objects(np.minimum(t, self.last), footprint)
        progress = shapely.line_locate_point(self.lines, shapely.points(footprint[:, :2]))
        velocity = state[:, 3].copy()
        dt, samples = cfg.planned_trajectory_sample_interval, cfg.planned_trajectory_samples
        poses, speeds = np.zeros((len(progress), samples, 3)), np.zeros((len(progress), samples))
        for k in range(samples):
            gap, lead_speed = self._leader(progress, footprint, owner, polygons, speed)
            accel = idm_model_acceleration(velocity, lead_speed, gap, self.target, cfg)
            progress = progress + dt * velocity
            velocity = np.maximum(velocity + dt * np.clip(accel, -cfg.decel_max, cfg.accel_max), 0.0)
            footprint = self._at(progress)
            poses[:, k], speeds[:, k] = footprint, velocity
        return self._plan(poses, speeds, pose[:, 2], state[:, 3], state[:, 5])

    def _at(self, progress: np.ndarray) -> np.ndarray:
        """Poses [B, 3] on each scene's path at ``progress`` [B], clamped to it (``get_state_at_progress``): one
        interpolation over the batch's paths laid end to end, 1 m apart."""
        s = np.clip(progress, 0.0, self.end) + self.offset
        return np.column_stack([np.interp(s, self.flat_arc, self.flat[:, i]) for i in range(3)])

    def _objects(self, frames: np.ndarray, footprint: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(scene of each object [K], polygons [K], speed along the ego's heading [K]) at each scene's frame, for
        the ego's footprint (centre poses [B, 3]): agents and static objects whose centre is within the radius, then
        the red lights on the route; only those that can meet a footprint or expanded path of the plan (within the
        footprint's half diagonal of the path, or touching the current footprint)."""
        boxes, owner, speed, lights, light_owner = [], [], [], [], []
        for b, (s, f) in enumerate(zip(self.scenes, frames, strict=True)):
            a, rows = s.arrays, s.arrays.slot[f]
            rows = rows[rows >= 0]
            statics = a.static_rows(f)
            box = np.concatenate([np.column_stack([a.agent_xy[rows], a.agent_yaw[rows], a.agent_extent[rows]]),
                                  np.column_stack([a.static_xy[statics], a.static_yaw[statics],
                                                   a.static_extent[statics]])]).reshape(-1, 5)
            along = np.hypot(*a.agent_velocity[rows].T) * np.cos(a.agent_yaw[rows] - footprint[b, 2])
            near = np.hypot(*(box[:, :2] - footprint[b, :2]).T) < self.cfg.occupancy_map_radius
            boxes.append(box[near])
            speed.append(np.concatenate([along, np.zeros(len(box) - len(rows))])[near])
            owner.append(np.full(int(near.sum()), b))
            red = [i for i in self.light_ids[b][a.light_onehot[f, :, RED] > 0] if i in self.paths[b].candidates]
            lights += [self.map_apis[b].lanes[i].polygon for i in red]
            light_owner.append(np.full(len(red), b))
        owner = np.concatenate(owner + light_owner).astype(np.int64)
        polygons = np.concatenate([box_polygons(np.concatenate(boxes)).reshape(-1), np.array(lights, object)])
        speed = np.concatenate([*speed, np.zeros(len(lights))])
        fp = self.footprint
        reach = max(np.hypot(fp.length / 2, fp.width / 2), fp.width / np.sqrt(2))  # a footprint on it, a square cap
        kept = shapely.dwithin(self.lines[owner], polygons, reach) | shapely.intersects(
            box_polygons(self._feet(footprint))[owner], polygons)
        return owner[kept], polygons[kept], speed[kept]

    def _feet(self, poses: np.ndarray) -> np.ndarray:
        """The ego's footprint boxes [B, 5] at centre poses [B, 3]."""
        return np.column_stack([poses, np.full((len(poses), 2), [self.footprint.length, self.footprint.width])])

    def _windows(self, progress: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each scene's path ahead of ``progress`` over target velocity x horizon (``trim_path``; its last segment
        where the progress is at the path's end) as linestrings [B], and the boxes [2, B, 5] of its square caps
        (the rectangles half the ego's width long that ``buffer``'s square cap_style adds at either end)."""
        horizon = self.cfg.planned_trajectory_samples * self.cfg.planned_trajectory_sample_interval
        s0, s1 = np.clip(progress, 0.0, self.end), np.clip(progress + self.target * horizon, 0.0, self.end)
        at_end = s0 >= self.end
        s0, s1 = np.where(at_end, self.second_last, s0), np.where(at_end, self.end, s1)
        inner = np.flatnonzero((self.local_arc > s0[self.point_scene]) & (self.local_arc < s1[self.point_scene]))
        scenes = np.arange(len(progress))
        coords = np.concatenate([self._at(s0)[:, :2], self.flat[inner, :2], self._at(s1)[:, :2]])
        owner = np.concatenate([scenes, self.point_scene[inner], scenes])
        rank = np.concatenate([np.full(len(scenes), -1), inner, np.full(len(scenes), len(self.flat))])
        order = np.lexsort((rank, owner))
        coords, owner = coords[order], owner[order]
        first, last = np.searchsorted(owner, scenes), np.searchsorted(owner, scenes, side="right") - 1
        r = self.footprint.width / 2
        ends = np.stack([coords[first], coords[last]])  # [2, B, 2]
        outward = np.stack([coords[first] - coords[first + 1], coords[last] - coords[last - 1]])
        u = outward / np.maximum(np.linalg.norm(outward, axis=-1, keepdims=True), 1e-12)
        caps = np.concatenate([ends + u * r / 2, np.arctan2(u[..., 1], u[..., 0])[..., None],
                               np.broadcast_to([r, 2 * r], (2, len(scenes), 2))], axis=-1)
        return shapely.linestrings(coords, indices=owner), caps

    def _leader(self, progress: np.ndarray, footprint: np.ndarray, owner: np.ndarray, polygons: np.ndarray,
                speed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gap [B], leader speed [B]) of each scene (``_get_leading_object``): the object nearest the footprint
        (centre poses [B, 3]) among those intersecting the expanded path, else the free road's end. An object meets
        the path buffered with square caps where it lies within half the ego's width of the path or meets a cap
        (exact up to the buffer's polygonal round joins)."""
        gap, lead_speed = self.end - progress - self.footprint.length / 2, np.zeros(len(progress))
        if not len(owner):
            return gap, lead_speed
        lines, caps = self._windows(progress)
        boxes = box_polygons(np.stack([self._feet(footprint), *caps]))[:, owner]  # footprint, both caps [3, K]
        hit = shapely.dwithin(lines[owner], polygons, self.footprint.width / 2) | shapely.intersects(
            boxes, polygons[None]).any(axis=0)
        distance = np.full(len(owner), np.inf)
        distance[hit] = shapely.distance(boxes[0, hit], polygons[hit])
        order = np.lexsort((distance, owner))
        nearest = order[np.unique(owner[order], return_index=True)[1]]
        nearest = nearest[np.isfinite(distance[nearest])]
        gap[owner[nearest]], lead_speed[owner[nearest]] = distance[nearest], speed[nearest]
        return gap, lead_speed

    def _plan(self, centres: np.ndarray, speeds: np.ndarray, yaw: np.ndarray, v: np.ndarray,
              yaw_rate: np.ndarray) -> Plan:
        """The samples' centre poses [B, S, 3] and speeds [B, S] as a world Plan of the dataset's poses."""
        heading = centres[..., 2]
        poses = centres.copy()
        poses[..., :2] = centres[..., :2] - self.footprint.centre_offset * np.stack([np.cos(heading),
                                                                                     np.sin(heading)], axis=-1)
        return speed_plan(poses, speeds, yaw, v, yaw_rate, self.cfg.planned_trajectory_sample_interval)


def speed_plan(poses: np.ndarray, speeds: np.ndarray, yaw: np.ndarray, v: np.ndarray, yaw_rate: np.ndarray,
               dt: float) -> Plan:
    """Poses [B, S, 3] ``dt`` apart with speeds [B, S] along their headings as a Plan with kinematics (world velocity
    and acceleration along the heading, yaw rate and acceleration), differences from the current speed ``v``, yaw
    and yaw rate [B] (the IDM and PDM-Closed planners' plans)."""
    heading = poses[..., 2]
    unwrapped = yaw[:, None] + np.unwrap(np.concatenate([yaw[:, None], heading], axis=1) - yaw[:, None], axis=1)
    rate = np.diff(unwrapped, axis=1) / dt
    accel = np.diff(np.concatenate([v[:, None], speeds], axis=1), axis=1) / dt
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    kinematics = np.concatenate([speeds[..., None] * direction, accel[..., None] * direction, rate[..., None],
                                 np.diff(np.concatenate([yaw_rate[:, None], rate], axis=1), axis=1)[..., None]
                                 / dt], axis=-1)
    return Plan(dt * np.arange(1, speeds.shape[1] + 1), poses, kinematics=kinematics)

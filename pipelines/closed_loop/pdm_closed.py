"""PDM-Closed (Dauner et al. 2023) as a closed-loop policy (``policy=pdm_closed``): the rule-based planner nuPlan
planners are compared against. Written from tuplan_garage's source (planning/simulation/planner/pdm_planner/), not
copied.

Per plan (``AbstractPDMClosedPlanner._get_closed_loop_trajectory``, abstract_pdm_closed_planner.py):
1. observation (``PDMObservation.update``, observation/pdm_observation.py): the agents and static objects within
   ``map_radius`` of the ego's centre, boxes moved at constant velocity, sampled every 0.2 s; red route lanes as
   stopped obstacles; objects overlapping the ego now are ignored from then on (``collided_track_ids``).
2. proposals (``_get_proposal_paths``, ``PDMProposalManager``): the route centreline (lane_route.py's path, fixed at
   the first plan) and its parallels at ``lateral_offsets`` (``parallel_discrete_path``), times the IDM target speeds
   ``speed_limit_fractions`` x the current lane's limit (``BatchIDMPolicy.update``): 3 x 5 = 15, path-major.
3. unrolling (``PDMGenerator.generate_proposals``): IDM (exponent 10, ``BatchIDMPolicy.propagate``, no clamp at 0)
   along each path, the leader searched at the first step and every ``leading_agent_update_rate`` steps (a step
   between copies the previous leader) among the forecasts intersecting the path's corridor, the rear axle placed
   on the path. The source's comment says "at first call or at update rate", but its code searches only at the
   rate, so its step 1 reads the zero-initialised row: a leader at progress 0, i.e. a full brake on every
   proposal's first 0.1 s. Executed at every replan (our `perfect` controller puts the ego on it), that brakes the
   ego to a stop within seconds; we follow the comment (docs/paper-notes.md, "PDM-Closed").
4. simulation (``PDMSimulator.simulate_proposals``): each 4 s proposal through the LQR tracker and kinematic bicycle
   (pipelines/closed_loop/tracker.py, the devkit's two-stage controller), from the ego's state.
5. scoring (pipelines/closed_loop/pdm_scorer.py) and 6. the best proposal's 8 s unrolled trajectory, or the
   emergency brake (``PDMEmergencyBrake``, utils/pdm_emergency_brake.py) when its first at-fault collision is within
   2 s and the ego is at most 5 m/s.

Where ours differs (docs/paper-notes.md, "PDM-Closed"): the centreline is lane_route's breadth-first route path (the
source searches with Dijkstra over the route's lanes after a route correction); the current lane's speed limit is
that of the path point nearest the ego's progress (the source: the on-route lane under the rear axle with the least
heading error); the drivable area is the map's lanes and connectors near the ego (no car parks in our shards); the
plan starts 0.1 s ahead (our simulator prepends the ego's state; the source's starts at the path pose now); the
bicycle starts each proposal at 0 steering angle (the source reads the ego's).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import shapely
import shapely.ops

from core.geometry import to_world
from core.scene import MapArrays
from modules.metrics.nuplan.trace import box_polygons
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.idm_planner import IDMPlannerConfig, IDMPlannerPolicy, idm_model_acceleration, speed_plan
from pipelines.closed_loop.lane_map import RED
from pipelines.closed_loop.pdm_scorer import Scene, score_proposals
from pipelines.closed_loop.policy import Plan
from pipelines.closed_loop.scenes import EvalScene
from pipelines.closed_loop.tracker import BicycleConfig, LQRConfig, LQRTracker


@dataclass(frozen=True)
class PDMClosedConfig:
    """pdm_closed_planner.yaml (script/config/simulation/planner/) and the classes' defaults."""

    lateral_offsets: tuple[float, ...] = (-1.0, 1.0)  # m, left positive, after the centreline
    speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    # idm_policies: fallback_target_velocity 15 m/s (as target_velocity: the lanes without a limit), accel_max 1.5
    idm: IDMPlannerConfig = field(default_factory=lambda: IDMPlannerConfig(
        target_velocity=15.0, min_gap_to_lead_agent=1.0, headway_time=1.5, accel_max=1.5, decel_max=3.0,
        occupancy_map_radius=50.0))
    idm_exponent: float = 10.0  # BatchIDMPolicy.propagate's acceleration_exponent
    interval_s: float = 0.1  # proposal_sampling / trajectory_sampling interval_length
    proposal_steps: int = 40  # proposal_sampling.num_poses (4 s)
    trajectory_steps: int = 80  # trajectory_sampling.num_poses (8 s)
    leading_agent_update_rate: int = 2  # PDMGenerator default
    observation_sample_res: int = 2  # PDMObservation default
    brake_time_s: float = 2.0  # PDMEmergencyBrake time_to_infraction_threshold
    brake_max_speed: float = 5.0  # max_ego_speed, m/s
    brake_accel: tuple[float, float] = (-4.05, 2.40)  # min_long_accel, max_long_accel


DEVKIT_LQR, PACIFICA_BICYCLE = LQRConfig(), BicycleConfig()  # the source's BatchLQRTracker / bicycle defaults


def parallel(xy: np.ndarray, heading: np.ndarray, offset: float) -> np.ndarray:
    """``parallel_discrete_path``: each point moved ``offset`` along its heading's left normal."""
    return xy + offset * np.column_stack([-np.sin(heading), np.cos(heading)])


class PDMClosedPolicy:
    """PDM-Closed over a batch of scenes (see the module docstring)."""

    deterministic = True
    scene_inputs = False

    def __init__(self, maps: Mapping[str, MapArrays], footprint: EgoFootprint, cfg: PDMClosedConfig = PDMClosedConfig(),
                 lqr: LQRConfig = DEVKIT_LQR, bicycle: BicycleConfig = PACIFICA_BICYCLE) -> None:
        self.cfg, self.footprint = cfg, footprint
        self.routes = IDMPlannerPolicy(maps, footprint, cfg.idm)  # the route paths and their documented fallbacks
        self.tracker = LQRTracker(lqr, bicycle, cfg.interval_s)
        self.rear = bicycle.rear_axle_offset  # the pose point lies this far ahead of the rear axle
        self.to_centre = bicycle.rear_axle_offset + footprint.centre_offset  # rear axle to box centre

    @property
    def fallbacks(self) -> dict[str, list[str]]:
        return self.routes.fallbacks

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        """Every scene's three paths (centreline first) from the route path of its first frame, and its map's lane
        polygons (prepared once: shapely.prepare for the scorer's point tests) with their on-route flags."""
        self.routes.reset(scenes, seed)
        self.scenes, self.ignored = scenes, [set() for _ in scenes]
        self.paths, self.lanes = [], []
        for p, lane_map in zip(self.routes.paths, self.routes.map_apis, strict=True):
            lines = [p.xy] + [parallel(p.xy, p.heading, o) for o in self.cfg.lateral_offsets]
            self.paths.append([_Path(xy) for xy in lines])
            lanes = [(i, m.polygon) for i, m in lane_map.lanes.items() if m.polygon is not None]
            polygons = np.array([g for _, g in lanes], object)
            shapely.prepare(polygons)
            self.lanes.append((polygons, np.array([i in p.candidates for i, _ in lanes], bool)))

    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        pass

    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        state = inputs["ego_state0"].astype(np.float64)
        pose = to_world(state[:, None, :3], inputs["origin"], inputs["heading"])[:, 0]
        h = np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
        rear = np.column_stack([pose[:, :2] - self.rear * h, pose[:, 2]])
        speed = np.hypot(state[:, 3], state[:, 4])
        c = self.cfg
        observed = [self._observe(b, min(t, scene.end - 1), rear[b]) for b, scene in enumerate(self.scenes)]
        ref, ref_speed = self._unroll(rear, state[:, 3], observed)  # [B, N, trajectory_steps + 1, (3)]
        rotation = np.stack([np.stack([h[:, 0], h[:, 1]], -1), np.stack([-h[:, 1], h[:, 0]], -1)], 1)  # [B, 2, 2]
        kin = np.concatenate([np.einsum("bi,bij->bj", state[:, 3:5], rotation),
                              np.einsum("bi,bij->bj", state[:, 6:8], rotation), state[:, [5, 8]]], -1)
        n = ref.shape[1]
        sim = self._simulate(ref[:, :, :c.proposal_steps + 1].reshape(-1, c.proposal_steps + 1, 3),
                             np.repeat(pose, n, 0), np.repeat(kin, n, 0)).reshape(len(ref), n, -1, 5)
        poses, speeds = [], []
        for b, obs in enumerate(observed):
            scores = score_proposals(self._boxes(sim[b, ..., :3]), sim[b, ..., :3], sim[b, ..., 3], sim[b, ..., 4],
                                     c.interval_s, obs["scene"])
            best = int(np.argmax(scores.total))
            if scores.collision_index[best] * c.interval_s <= c.brake_time_s and speed[b] <= c.brake_max_speed:
                p, v = self._brake(rear[b], state[b, 3], state[b, 6])
            else:
                p, v = ref[b, best, 1:], ref_speed[b, best, 1:]
            poses.append(p)
            speeds.append(v)
        poses = np.stack(poses)
        poses[..., :2] += self.rear * np.stack([np.cos(poses[..., 2]), np.sin(poses[..., 2])], -1)
        return speed_plan(poses, np.stack(speeds), pose[:, 2], state[:, 3], state[:, 5], c.interval_s)

    def _boxes(self, rear: np.ndarray) -> np.ndarray:
        """Footprint boxes [..., 5] of rear-axle poses [..., 3]."""
        centre = rear[..., :2] + self.to_centre * np.stack([np.cos(rear[..., 2]), np.sin(rear[..., 2])], -1)
        size = np.broadcast_to([self.footprint.length, self.footprint.width], (*rear.shape[:-1], 2))
        return np.concatenate([centre, rear[..., 2:3], size], -1)

    def _observe(self, b: int, frame: int, rear: np.ndarray) -> dict:
        """Objects of scene ``b`` at ``frame`` for the ego at rear-axle pose ``rear``: the scorer's ``Scene`` of
        their forecasts (boxes [M, K, 5]), and what ``_leader`` reads, built once a plan: the polygons of the
        forecasts and the red route lanes at each sample [M / observation_sample_res, K + R], their speeds (0 if
        static) and yaws; the map lanes within ``occupancy_map_radius`` (prepared at ``reset``)."""
        c, a = self.cfg, self.scenes[b].arrays
        ego = self._boxes(rear)
        rows = a.slot[frame]
        tracks = np.flatnonzero(rows >= 0)
        rows = rows[tracks]
        statics = np.arange(len(a.static_frame))[a.static_rows(frame)]
        ids = np.concatenate([tracks, -1 - a.static_track[statics]])
        box = np.concatenate([np.column_stack([a.agent_xy[rows], a.agent_yaw[rows], a.agent_extent[rows]]),
                              np.column_stack([a.static_xy[statics], a.static_yaw[statics],
                                               a.static_extent[statics]])]).reshape(-1, 5)
        velocity = np.concatenate([a.agent_velocity[rows], np.zeros((len(statics), 2))])
        near = np.hypot(*(box[:, :2] - ego[:2]).T) <= c.idm.occupancy_map_radius
        overlap = shapely.intersects(box_polygons(box), box_polygons(ego))
        self.ignored[b].update(ids[overlap].tolist())
        keep = near & ~np.isin(ids, list(self.ignored[b]))
        box, velocity = box[keep], velocity[keep]
        static = np.arange(len(keep))[keep] >= len(tracks)
        sample = c.interval_s * c.observation_sample_res * (np.arange(c.trajectory_steps + 1)
                                                            // c.observation_sample_res)
        boxes = np.repeat(box[None], len(sample), 0)
        boxes[..., :2] += sample[:, None, None] * velocity[None]
        speed = np.hypot(*velocity.T)
        route = self.routes.paths[b]
        lane_map = self.routes.map_apis[b]
        red = [i for i in self.routes.light_ids[b][a.light_onehot[frame, :, RED] > 0] if i in route.candidates]
        lane_polygons, on_route = self.lanes[b]
        near_lanes = shapely.distance(lane_polygons, shapely.Point(ego[:2])) <= c.idm.occupancy_map_radius
        scene = Scene(boxes, static, static | (speed <= 0.05), lane_polygons[near_lanes], on_route[near_lanes],
                      self.paths[b][0].line, lane_map.in_intersection)
        red = np.array([lane_map.lanes[i].polygon for i in red], object)
        distinct = boxes[::c.observation_sample_res]  # the forecasts change once a sample
        polygons = np.concatenate([box_polygons(distinct), np.broadcast_to(red, (len(distinct), len(red)))], 1)
        return {"scene": scene, "polygons": polygons,
                "speed": np.concatenate([np.where(static, 0.0, speed), np.zeros(len(red))]),
                "yaw": np.concatenate([box[:, 2], np.zeros(len(red))])}

    def _unroll(self, rear: np.ndarray, v0: np.ndarray, observed: list[dict]) -> tuple[np.ndarray, np.ndarray]:
        """IDM states of every scene's 15 proposals from rear-axle poses [B, 3] and speeds [B]: rear-axle poses
        [B, N, S + 1, 3] and speeds [B, N, S + 1] (``PDMGenerator``). All scenes' paths [P] step together (the
        arithmetic is elementwise, so each proposal's numbers are those of a path alone)."""
        c = self.cfg
        fractions, steps = np.array(c.speed_limit_fractions), c.trajectory_steps
        n_long, n_lat = len(fractions), len(self.paths[0])
        paths = [p for scene_paths in self.paths for p in scene_paths]  # scene-major, centreline first
        start = shapely.line_locate_point(np.array([p.line for p in paths], object),
                                          shapely.points(np.repeat(rear[:, :2], n_lat, 0)))
        targets = []
        for b, route in enumerate(self.routes.paths):  # the limit at the centreline's progress
            targets.append(fractions * route.speed_limit[min(np.searchsorted(route.arc, start[b * n_lat]),
                                                             len(route.arc) - 1)])
        target = np.repeat(np.stack(targets), n_lat, 0)  # [P, n_long]
        reach = start + target.max(axis=1) * steps * c.interval_s
        lines = np.array([p.substring(x, r) for p, x, r in zip(paths, start, reach, strict=True)], object)
        corridors = shapely.buffer(lines, self.footprint.width / 2, cap_style="square")
        candidates = _Candidates([observed[i // n_lat] for i in range(len(paths))], paths, corridors)
        ends = np.column_stack([[p.length for p in paths], np.zeros(len(paths)),
                                np.full(len(paths), self.footprint.length / 2)])[:, None]  # no leader: the path's end
        x = np.repeat(start[:, None], n_long, 1)
        v = np.repeat(np.repeat(v0, n_lat)[:, None], n_long, 1)
        progress, speeds = [x], [v]
        for k in range(1, steps + 1):
            if k == 1 or k % c.leading_agent_update_rate == 0:
                rear_now = np.stack([p.at(xi) for p, xi in zip(paths, x, strict=True)])
                lead = self._leader(candidates, k // c.observation_sample_res, x, rear_now, ends)  # progress, speed,
                # rear length [P, n_long, 3]
            gap = lead[..., 0] - x - lead[..., 2]
            accel = np.clip(idm_model_acceleration(v, lead[..., 1], gap, target, c.idm, c.idm_exponent),
                            -c.idm.decel_max, c.idm.accel_max)
            x, v = x + c.interval_s * v, v + c.interval_s * accel
            progress.append(x)
            speeds.append(v)
        progress = np.stack(progress, 1)  # [P, S + 1, n_long]
        poses = np.stack([p.at(xi.reshape(-1)).reshape(*xi.shape, 3) for p, xi in zip(paths, progress, strict=True)])
        shape = (len(rear), n_lat, steps + 1, n_long)
        return (poses.reshape(*shape, 3).transpose(0, 1, 3, 2, 4).reshape(len(rear), -1, steps + 1, 3),
                np.stack(speeds, 1).reshape(shape).transpose(0, 1, 3, 2).reshape(len(rear), -1, steps + 1))

    def _leader(self, candidates: _Candidates, sample: int, x: np.ndarray, rear: np.ndarray,
                ends: np.ndarray) -> np.ndarray:
        """(progress, speed, rear length) [P, n, 3] of each proposal's leader (``_update_leading_agents``) at
        progress ``x`` [P, n] and rear-axle poses [P, n, 3]: of the forecasts and red lanes at ``sample`` in its
        path's corridor, the one ahead (centroid's progress beyond ``x``) nearest the ego's footprint, else
        ``ends``."""
        polygons = candidates.polygons[:, sample]  # [P, I]
        if not polygons.shape[-1]:
            return np.broadcast_to(ends, (*x.shape, 3))
        distance = shapely.distance(box_polygons(self._boxes(rear))[..., None], polygons[:, None])  # [P, n, I]
        distance = np.where(candidates.along[:, sample, None] > x[..., None], distance, np.inf)
        nearest = distance.argmin(axis=-1)[..., None]
        gap = np.take_along_axis(distance, nearest, -1)[..., 0]
        speed = np.take_along_axis(candidates.speed[:, sample], nearest[..., 0], -1)
        yaw = np.take_along_axis(candidates.yaw[:, sample], nearest[..., 0], -1)
        found = np.stack([x + gap, speed * np.cos(yaw - rear[..., 2]), np.zeros(x.shape)], -1)
        return np.where(np.isfinite(gap)[..., None], found, ends)

    def _simulate(self, reference: np.ndarray, pose: np.ndarray, kinematics: np.ndarray) -> np.ndarray:
        """Rear-axle x, y, yaw, speed, acceleration [N, S + 1, 5] of the proposals' references [N, S + 1, 3] tracked
        from the egos' poses [N, 3] and world kinematics [N, 6] (``PDMSimulator``), the tracker's profiles fitted
        once (``BatchLQRTracker.update``, batch_lqr.py)."""
        steps, dt = reference.shape[1] - 1, self.cfg.interval_s
        ref = reference.copy()
        ref[..., :2] += self.rear * np.stack([np.cos(ref[..., 2]), np.sin(ref[..., 2])], -1)
        fitted = self.tracker.fit_plan(Plan(dt * np.arange(steps + 1), ref), ref[:, 0])
        state = self.tracker.bicycle.initial_state(pose, kinematics)
        out = np.zeros((len(ref), steps + 1, 5))
        out[:, 0] = np.column_stack([state.x, state.y, state.yaw, state.speed, state.accel])
        for k in range(steps):
            state = self.tracker.step_along(state, fitted, k * dt)[0]
            out[:, k + 1] = np.column_stack([state.x, state.y, state.yaw, state.speed, state.accel])
        return out

    def _brake(self, rear: np.ndarray, v: float, a: float) -> tuple[np.ndarray, np.ndarray]:
        """``PDMEmergencyBrake._generate_trajectory``: poses along the heading at the correcting velocity (a P
        controller's, clipped to the comfort bounds), with 0 speeds as the source's states carry."""
        lo, hi = self.cfg.brake_accel
        if v > 0.2:
            correcting = 1.1 * (v + float(np.clip(-10.0 * v, lo, hi)))
        else:
            correcting = float(np.clip(-4.0 * v - a, lo, hi))
        times = self.cfg.interval_s * np.arange(1, self.cfg.trajectory_steps + 1)
        h = np.array([np.cos(rear[2]), np.sin(rear[2])])
        poses = np.column_stack([rear[:2] + correcting * times[:, None] * h, np.full(len(times), rear[2])])
        return poses, np.zeros(len(times))


class _Candidates:
    """Each path's possible leaders at each forecast sample [P, M', I] (``_leader``): the forecasts and red lanes
    whose polygons intersect the path's corridor, in object order, padded (None polygons, progress -inf, speed and
    yaw 0); their centroids' progress along the path, speeds and yaws."""

    def __init__(self, observed: list[dict], paths: list[_Path], corridors: np.ndarray) -> None:
        hits = [shapely.intersects(c, obs["polygons"]) for obs, c in zip(observed, corridors, strict=True)]
        width = max(h.sum(axis=1).max(initial=0) for h in hits)
        shape = (len(paths), len(hits[0]), width)
        self.polygons, self.along = np.full(shape, None, object), np.full(shape, -np.inf)
        self.speed, self.yaw = np.zeros(shape), np.zeros(shape)
        for i, (obs, path, hit) in enumerate(zip(observed, paths, hits, strict=True)):
            order = np.argsort(~hit, axis=1, kind="stable")[:, :width]  # the hits first, in object order
            sample, slot = np.nonzero(np.take_along_axis(hit, order, 1))
            obj = order[sample, slot]
            self.polygons[i, sample, slot] = obs["polygons"][sample, obj]
            self.along[i, sample, slot] = shapely.line_locate_point(path.line, shapely.centroid(self.polygons[i, sample,
                                                                                                             slot]))
            self.speed[i, sample, slot], self.yaw[i, sample, slot] = obs["speed"][obj], obs["yaw"][obj]


@dataclass
class _Path:
    """A proposal path (``PDMPath``): points [n, 2], arc length, heading and its linestring."""

    xy: np.ndarray

    def __post_init__(self) -> None:
        self.arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1))])
        tangent = np.gradient(self.xy, axis=0)
        self.heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
        self.line = shapely.LineString(self.xy)
        self.length = float(self.arc[-1])

    def at(self, progress: np.ndarray) -> np.ndarray:
        """Poses [n, 3] at ``progress``, clipped to (1e-5, length) (``PDMPath.interpolate``)."""
        s = np.clip(progress, 1e-5, self.length)
        return np.column_stack([np.interp(s, self.arc, self.xy[:, 0]), np.interp(s, self.arc, self.xy[:, 1]),
                                np.interp(s, self.arc, self.heading)])

    def substring(self, start: float, end: float) -> shapely.LineString:
        return shapely.ops.substring(self.line, float(np.clip(start, 0, self.length)),
                                     float(np.clip(end, 0, self.length)))

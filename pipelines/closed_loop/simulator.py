"""Log-replay closed-loop simulation: the ego follows the policy; other agents replay the log, or
(``reactive_agents``) vehicles are driven by IDM: along their logged paths (``reactive_model: logged_path``,
``pipelines.closed_loop.reactive``) or along the lane graph as nuPlan's CLS-R agents (``lane_graph``,
``pipelines.closed_loop.idm_agents``; a scene whose map has no lane polygons replays the log, with a warning).

All scenes of a batch step together. Each frame, every scene's simulated state goes through the same
feature builder as the shards (``pipelines.features.build_step`` on the scene with its ego replaced by the
simulated one; computed for all scenes at once by ``pipelines.features.StepBatch``, which gives the same arrays),
the policy plans (or only observes, between replanning frames), and the ego moves to the plan's pose one frame
later (linear interpolation on the plan's time grid: the plan's first step is
executed). The ego's history, velocities and accelerations are the simulated ones: an MPC plan's own
(interpolated like the poses: its controls act on the accelerations, which reach the positions later), or
backward differences of the simulated poses for plans of poses only; from the log's state at the start.
With ``ego_controller: lqr`` the ego instead follows the plan as nuPlan's two-stage controller drives it (an LQR
tracker's commands through a kinematic bicycle, ``pipelines.closed_loop.tracker``), with the bicycle's kinematics.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from core.contract import InputSpec
from core.errors import InputError
from core.geometry import wrap_to_pi
from core.scene import MapArrays, SceneArrays
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.idm_agents import IDMAgents, IDMAgentsConfig
from pipelines.closed_loop.lane_map import LaneMap
from pipelines.closed_loop.policy import Plan, Policy
from pipelines.closed_loop.reactive import IDMConfig, ReactiveAgents
from pipelines.closed_loop.scenes import EvalScene
from pipelines.closed_loop.tracker import BicycleConfig, LQRConfig, LQRTracker
from pipelines.features import StepBatch, build_ego_step, build_step

log = logging.getLogger(__name__)
# Columns of SceneArrays.ego_kinematics in a Plan's kinematics order: vx, vy, ax, ay, yaw rate, yaw acceleration.
KINEMATICS = [0, 1, 2, 3, 5, 6]
EGO_CONTROLLERS = ("perfect", "lqr")
REACTIVE_MODELS = ("logged_path", "lane_graph")


@dataclass(frozen=True)
class SimulationConfig:
    frame_s: float = 0.1  # the shards' frame interval (10 Hz)
    replan_every: int = 1  # frames between two plans (1: replan every frame, as l5kit's closed loop)
    reactive_agents: bool = False  # logged vehicles follow their paths with IDM (pipelines/closed_loop/reactive.py)
    idm: IDMConfig = IDMConfig()
    footprint: EgoFootprint = EgoFootprint(4.87, 1.85)  # the ego box reactive agents keep their distance to
    # perfect: the ego is put on the plan one frame later; lqr: nuPlan's two-stage controller drives it
    ego_controller: str = "perfect"
    lqr: LQRConfig = LQRConfig()  # the lqr controller's tracker
    bicycle: BicycleConfig = BicycleConfig()  # and its motion model (the Pacifica by default)
    # with reactive_agents, logged_path: IDM along the logged paths (idm); lane_graph: nuPlan's CLS-R agents
    reactive_model: str = "logged_path"
    idm_agents: IDMAgentsConfig = IDMAgentsConfig()  # the lane_graph agents' parameters

    def __post_init__(self) -> None:
        if self.ego_controller not in EGO_CONTROLLERS:
            raise InputError(f"simulation.ego_controller={self.ego_controller!r}: expected one of "
                             f"{', '.join(EGO_CONTROLLERS)}")
        if self.reactive_model not in REACTIVE_MODELS:
            raise InputError(f"simulation.reactive_model={self.reactive_model!r}: expected one of "
                             f"{', '.join(REACTIVE_MODELS)}")

    @property
    def lane_graph(self) -> bool:
        """Whether vehicles are nuPlan's CLS-R agents."""
        return self.reactive_agents and self.reactive_model == "lane_graph"


@dataclass
class Rollout:
    """A batch of simulated scenes, aligned on frames [B, T] (T = the longest scene's end)."""

    scene_ids: list[str]
    map_ids: list[str]
    seed: int
    time_s: np.ndarray  # [B, T] from the scene's first frame
    sim_pose: np.ndarray  # [B, T, 3] x, y, yaw world (the log's up to the start frame)
    log_pose: np.ndarray  # [B, T, 3]
    log_valid: np.ndarray  # bool [B, T]: frames the scene has
    mask: np.ndarray  # bool [B, T]: evaluated frames, start .. end - 1
    simulated: np.ndarray  # bool [B, T]: frames the policy produced, start + 1 .. end - 1
    agent_boxes: np.ndarray  # [B, T, A, 5] the other agents as simulated (logged, or reactive)
    agent_valid: np.ndarray  # bool [B, T, A]
    plans: dict[int, Plan] = field(default_factory=dict)  # planning frame -> plan of every scene
    policy_s: float = 0.0  # wall time inside the policy
    total_s: float = 0.0  # wall time of the whole rollout
    agent_category: np.ndarray | None = None  # int8 [B, T, A] core.scene.Category, -1 absent (l5kit's filter)


def agent_boxes(scenes: list[SceneArrays], frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Agent boxes [B, T, A, 5] (x, y, yaw, length, width) and validity [B, T, A] of scenes on T frames."""
    width = max((s.slot.shape[1] for s in scenes), default=0)
    boxes = np.zeros((len(scenes), frames, width, 5))
    valid = np.zeros((len(scenes), frames, width), bool)
    for b, a in enumerate(scenes):
        n = min(frames, a.num_frames)
        rows = a.slot[:n]
        ok = rows >= 0
        r = np.where(ok, rows, 0)
        box = np.concatenate([a.agent_xy[r], a.agent_yaw[r][..., None], a.agent_extent[r]], axis=-1)
        boxes[b, :n, : rows.shape[1]] = np.where(ok[..., None], box, 0.0)
        valid[b, :n, : rows.shape[1]] = ok
    return boxes, valid


def agent_categories(scenes: list[SceneArrays], frames: int) -> np.ndarray:
    """int8 [B, T, A] Category of the agent in each of ``agent_boxes``' slots, -1 where absent."""
    category = np.full((len(scenes), frames, max((s.slot.shape[1] for s in scenes), default=0)), -1, np.int8)
    for b, a in enumerate(scenes):
        rows = a.slot[: min(frames, a.num_frames)]
        category[b, : len(rows), : rows.shape[1]] = np.where(rows >= 0, a.agent_category[np.maximum(rows, 0)], -1)
    return category


def _interpolate(plan: Plan, current: np.ndarray, current_kinematics: np.ndarray,
                 elapsed_s: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Poses [B, 3] and, for plans that carry them, kinematics [B, 6] at ``elapsed_s`` along the plans (time
    0 = the current state), linearly between the plan's steps; held at the end."""
    times = np.concatenate([[0.0], plan.times])
    poses = np.concatenate([current[:, None], plan.poses], axis=1)
    poses[..., 2] = current[:, None, 2] + np.unwrap(poses[..., 2] - current[:, None, 2], axis=1)
    k = int(np.clip(np.searchsorted(times, elapsed_s, side="right") - 1, 0, len(times) - 2))
    w = np.clip((elapsed_s - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)
    out = (1 - w) * poses[:, k] + w * poses[:, k + 1]
    out[:, 2] = wrap_to_pi(out[:, 2])
    if plan.kinematics is None:
        return out, None
    kin = np.concatenate([current_kinematics[:, None], plan.kinematics], axis=1)
    return out, (1 - w) * kin[:, k] + w * kin[:, k + 1]


class Simulator:
    """``maps`` (the shards' maps by id) are what lane-graph agents drive on: at least one with lane polygons."""

    def __init__(self, features: InputSpec, cfg: SimulationConfig = SimulationConfig(),
                 maps: Mapping[str, MapArrays] | None = None) -> None:
        self.features, self.cfg, self.maps = features, cfg, dict(maps or {})
        self.lane_maps: dict[str, LaneMap | None] = {}
        if cfg.lane_graph and not any(_has_polygons(m) for m in self.maps.values()):
            raise InputError("simulation.reactive_model=lane_graph drives agents on lane polygons, which none of "
                             "the shards' maps has (Lyft has none): use simulation.reactive_model=logged_path")

    def inputs(self, scenes: list, frames: list[int], scene_inputs: bool = True) -> dict[str, np.ndarray]:
        """Stacked ``build_step`` arrays of every scene at its frame (without ``scene_inputs``, only the frame and
        the ego state: ``build_ego_step``), one scene at a time: the reference ``run``'s ``StepBatch`` equals."""
        build = build_step if scene_inputs else build_ego_step
        steps = [build(s, t, self.features) for s, t in zip(scenes, frames, strict=True)]
        return {k: np.stack([step[k] for step in steps]) for k in steps[0]}

    def run(self, scenes: list[EvalScene], policy: Policy, seed: int, keep_plans: bool = False,
            on_step: Callable[[], None] | None = None) -> Rollout:
        """Simulate every scene from its start to its end; ``keep_plans`` records each plan (for renders),
        ``on_step`` is called after every frame (a progress bar)."""
        began = time.perf_counter()
        policy_s = 0.0
        frames = max(s.end for s in scenes)
        live, ego = self._live(scenes)
        lane_agents = [self._lane_agents(a, s) for a, s in zip(live, scenes, strict=True)] if self.cfg.lane_graph \
            else [None] * len(scenes)
        live = [a if g is None else g.with_rows(a) for a, g in zip(live, lane_agents, strict=True)]
        steps = StepBatch(live, self.features)
        if self.cfg.reactive_agents:  # the agents move in the step builder's arrays, which the scenes view
            live = [replace(a, **{k: getattr(steps, k)[o: o + len(a.agent_xy)]
                                  for k in ("agent_xy", "agent_yaw", "agent_velocity")})
                    for a, o in zip(live, steps.agent_offset, strict=True)]
            steps.scenes, steps.static_agents = live, False
        tracker = LQRTracker(self.cfg.lqr, self.cfg.bicycle, self.cfg.frame_s) \
            if self.cfg.ego_controller == "lqr" else None
        controlled = None  # the tracker's bicycle states, from the log's at the start
        reactive = lane_agents if self.cfg.lane_graph else [
            ReactiveAgents(a, s.start, self.cfg.frame_s, self.cfg.idm) if self.cfg.reactive_agents else None
            for a, s in zip(live, scenes, strict=True)]
        log_pose, log_valid, time_s = self._log(scenes, frames)
        # the live scenes: a planner that reads the other agents from them sees them as simulated (reactive or not)
        policy.reset([replace(s, arrays=a) for s, a in zip(scenes, live, strict=True)], seed)
        plan, planned_at, plans = None, 0, {}
        start = min(s.start for s in scenes)
        ends = np.array([s.end for s in scenes])
        index = np.arange(len(scenes))
        for t in range(frames - 1):
            at = np.minimum(t, ends - 1)
            inputs = steps.step(at, *ego, policy.scene_inputs)
            if on_step is not None:
                on_step()
            current = np.column_stack([ego[0][index, at], ego[1][index, at]])
            tic = time.perf_counter()
            if t < start:
                policy.observe(inputs, t)
                policy_s += time.perf_counter() - tic
                continue
            if (t - start) % self.cfg.replan_every == 0:
                plan, planned_at, origin = policy.plan(inputs, t), t, current
                if keep_plans:
                    plans[t] = plan
            else:
                policy.observe(inputs, t)
            policy_s += time.perf_counter() - tic
            kinematics = ego[2][index, at][:, KINEMATICS]
            if tracker is None:
                nxt, nxt_kin = _interpolate(plan, current, kinematics, (t + 1 - planned_at) * self.cfg.frame_s)
            else:
                if controlled is None:
                    controlled = tracker.bicycle.initial_state(current, kinematics)
                controlled, nxt, nxt_kin = tracker.step(controlled, plan, origin, (t - planned_at) * self.cfg.frame_s)
            moving = np.flatnonzero(t + 1 < ends)
            for b in moving:
                if reactive[b] is not None:
                    steps.slot[b, t + 1:, self._move_agents(reactive[b], live[b], t)] = -1  # out of range
            self._advance(ego, moving, t + 1, nxt[moving], None if nxt_kin is None else nxt_kin[moving])
        sim_pose = np.zeros_like(log_pose)
        for b, a in enumerate(live):
            n = min(frames, a.num_frames)
            sim_pose[b, :n] = np.column_stack([a.ego_xy[:n], a.ego_yaw[:n]])
        index = np.arange(frames)[None]
        starts = np.array([[s.start] for s in scenes])
        mask = (index >= starts) & (index < ends[:, None])
        boxes, valid = agent_boxes(live, frames)
        return Rollout([s.scene_id for s in scenes], [s.map_id for s in scenes], seed, time_s, sim_pose, log_pose,
                       log_valid, mask, mask & (index > starts), boxes, valid, plans, policy_s,
                       time.perf_counter() - began, agent_categories(live, frames))

    @staticmethod
    def _live(scenes: list[EvalScene]) -> tuple[list[SceneArrays], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The scenes with their own copies of what the simulation changes (the ego), and those copies: the
        batch's ego arrays [B, F, 2], [B, F], [B, F, 7] (F the longest scene's frames, zeros after a scene's end),
        of which each scene's ``ego_xy``, ``ego_yaw``, ``ego_kinematics`` are views."""
        frames = max(s.arrays.num_frames for s in scenes)
        xy, yaw, kinematics = np.zeros((len(scenes), frames, 2)), np.zeros((len(scenes), frames)), \
            np.zeros((len(scenes), frames, 7))
        live = []
        for b, s in enumerate(scenes):
            a, n = s.arrays, s.arrays.num_frames
            xy[b, :n], yaw[b, :n], kinematics[b, :n] = a.ego_xy, a.ego_yaw, a.ego_kinematics
            live.append(replace(a, ego_xy=xy[b, :n], ego_yaw=yaw[b, :n], ego_kinematics=kinematics[b, :n]))
        return live, (xy, yaw, kinematics)

    def _lane_agents(self, scene: SceneArrays, s: EvalScene) -> IDMAgents | None:
        """The scene's lane-graph agents at its start; None (log replay, one warning) where its map has no lane
        polygons."""
        if s.map_id not in self.lane_maps:
            arrays = self.maps.get(s.map_id)
            self.lane_maps[s.map_id] = LaneMap.build(arrays, s.map_id) if _has_polygons(arrays) else None
            if self.lane_maps[s.map_id] is None:
                log.warning("lane-graph agents: map %s has no lane polygons: the agents of its scenes (first %s) "
                            "replay the log", s.map_id, s.scene_id)
        lane_map = self.lane_maps[s.map_id]
        if lane_map is None:
            return None
        box, speed = self._ego_box(scene, s.start)
        return IDMAgents(scene, lane_map, lane_map.scene_lane_ids(s), s.start, s.end, self.cfg.frame_s, box, speed,
                         self.cfg.idm_agents)

    def _ego_box(self, scene: SceneArrays, t: int) -> tuple[np.ndarray, float]:
        """The ego's footprint (x, y, yaw, length, width) and speed at frame t."""
        f = self.cfg.footprint
        yaw = scene.ego_yaw[t]
        centre = scene.ego_xy[t] + f.centre_offset * np.array([np.cos(yaw), np.sin(yaw)])
        return np.array([*centre, yaw, f.length, f.width]), float(np.linalg.norm(scene.ego_kinematics[t, 0:2]))

    def _move_agents(self, agents: ReactiveAgents | IDMAgents, scene: SceneArrays, t: int) -> list[int]:
        """Reactive agents from frame t to t + 1, keeping their distance to the ego box at t; the tracks that
        left the scene (lane-graph agents out of range)."""
        box, speed = self._ego_box(scene, t)
        if isinstance(agents, IDMAgents):
            return agents.step(scene, t, box, speed)
        agents.step(t, box[:2], tuple(box[3:]), speed)
        return []

    def _advance(self, ego: tuple[np.ndarray, np.ndarray, np.ndarray], rows: np.ndarray, t: int, pose: np.ndarray,
                 kinematics: np.ndarray | None) -> None:
        """Put the egos of scenes ``rows`` at ``pose`` [R, 3] in frame t, with the plan's velocities and
        accelerations [R, 6] when it has them (an MPC plan), else those of backward differences of the simulated
        poses."""
        dt = self.cfg.frame_s
        xy, yaw, state = ego
        xy[rows, t], yaw[rows, t] = pose[:, :2], pose[:, 2]
        prev = state[rows, t - 1]
        unwrapped = prev[:, 4] + wrap_to_pi(pose[:, 2] - prev[:, 4])
        if kinematics is not None:
            state[rows, t] = np.column_stack([kinematics[:, :4], unwrapped, kinematics[:, 4:]])
            return
        v = (pose[:, :2] - xy[rows, t - 1]) / dt
        rate = (unwrapped - prev[:, 4]) / dt
        state[rows, t] = np.column_stack([v[:, 0], v[:, 1], (v[:, 0] - prev[:, 0]) / dt, (v[:, 1] - prev[:, 1]) / dt,
                                          unwrapped, rate, (rate - prev[:, 5]) / dt])

    @staticmethod
    def _log(scenes: list[EvalScene], frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pose = np.zeros((len(scenes), frames, 3))
        valid = np.zeros((len(scenes), frames), bool)
        time_s = np.zeros((len(scenes), frames))
        for b, s in enumerate(scenes):
            a, n = s.arrays, min(frames, s.arrays.num_frames)
            pose[b, :n] = np.column_stack([a.ego_xy[:n], a.ego_yaw[:n]])
            valid[b, :n] = True
            time_s[b, :n] = a.timestamp_s[:n] - a.timestamp_s[0]
        return pose, valid, time_s


def _has_polygons(arrays: MapArrays | None) -> bool:
    """Whether a map holds lane polygons (nuPlan's; Lyft's shards hold none)."""
    return arrays is not None and any(p is not None for p in arrays.lane_polygons)

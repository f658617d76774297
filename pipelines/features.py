"""The feature builder: one causal-window sample from a scene's stored frames, in the ego-perturbed goal frame.

Shared by training (the datamodules build samples from shards) and closed-loop simulation (the simulator
builds the same arrays from its simulated state), so both see exactly the same input representation.
Every window frame gets its own frame: origin = ego position + N(0, std^2) noise, x-axis towards the scene
goal (CCIL, ``frame: goal``) or along the ego's heading (``frame: ego``, the l5kit baselines' agent frame).
With an ego perturbation (BC-perturb, ``core/perturbation.py``) the current ego pose itself moves before the
frame is built, and the target is the kinematic refit from there back to the logged path. Features (documented in
docs/shards.md):

- ego (7), by ``ego_mode`` (Table 2's ego rows): ``goal`` (the paper's choice: no ego state, only the goal):
  goal x, goal y, 1, 0, 0, 0, 0; ``full`` (explicit ego features): x, y, cos yaw, sin yaw, vx, vy, 1;
  ``position`` (ego coordinate only): x, y, 0, 0, 0, 0, 1; ``history`` (Vector-Chauffeur's past poses,
  5 x ``ego_history`` wide): the ego's poses at the frame and the ``ego_history`` - 1 before it, ``future_stride``
  frames apart, newest first, each x, y, cos yaw, sin yaw, 1 (zeros before the scene start)
- agents (num_agents x agent_history x 7): x, y, cos yaw, sin yaw, vx, vy, category + 1 (0 = padding)
- lanes (num_lanes x lane_points x 10): centre x, y, left x, y, right x, y, light green, yellow, red, unknown
- crosswalks (num_crosswalks x crosswalk_points x 5): x, y, dx, dy to the next point, 1
- raster (C x H x W uint8, only with ``raster`` set: Raster-perturb): the newest frame's BEV image in its frame
  (``pipelines/raster.py``: agents' and the ego's boxes per drawn frame, drivable area, lanes by light, crosswalks)
- target (future_steps x 3): future ego x, y, yaw in the newest frame's frame; ego_state0 (9): the MPC state
  (pose in that frame, velocities and accelerations in the ego's body frame).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from core.contract import InputSpec
from core.errors import InputError
from core.geometry import rotate_into_frames, to_frames, wrap_to_pi
from core.perturbation import EgoPerturbation, blend_past, perturbed_future
from core.scene import LightState, SceneArrays
from pipelines.lane_graph import ADJACENCY_KEYS, lane_adjacency, scene_links
from pipelines.raster import rasterise

# The frame's goal lies this far beyond the scene's stored goal along the logged final heading: near the end of a
# scene (a queue, a stop) the stored goal is within centimetres of the ego and the direction to it, the frame's
# x-axis, would be noise or flip by pi once passed (docs/paper-notes.md, "Goal-oriented frame").
GOAL_LOOKAHEAD_M = 20.0


def index_scene(ego_xy, ego_yaw, timestamp_ns, goal, agent_frame, agent_track, agent_xy, agent_yaw,
                agent_velocity, agent_category, agent_extent, light_frame, light_lane_index, light_state,
                lane_geometry, lane_has_light, crosswalks, margin_m: float,
                lane_links: np.ndarray | None = None) -> SceneArrays:
    """Index a scene: a dense (frame, track) table, and only the map elements within reach of its ego path
    (with the lane graph's edges among them, ``lane_links`` over the map's lanes); the goal moved
    ``GOAL_LOOKAHEAD_M`` on along the logged final heading."""
    tracks, track_index = np.unique(agent_track, return_inverse=True)
    slot = np.full((len(ego_xy), len(tracks)), -1, np.int32)
    slot[agent_frame, track_index] = np.arange(len(agent_frame), dtype=np.int32)
    lo, hi = ego_xy.min(axis=0) - margin_m, ego_xy.max(axis=0) + margin_m
    near = _boxes_overlap(lane_geometry[..., 0:2], lo, hi)
    lane_ids = np.flatnonzero(near)
    light = np.zeros((len(ego_xy), len(lane_ids), 4), np.float32)
    light[:, lane_has_light[lane_ids], 3] = 1.0  # controlled lanes are UNKNOWN unless a state is stored
    position = np.full(len(lane_has_light), -1)
    position[lane_ids] = np.arange(len(lane_ids))
    rows = position[light_lane_index] >= 0
    f, n, s = light_frame[rows], position[light_lane_index[rows]], light_state[rows]
    light[f, n, :] = 0.0
    for state, column in ((LightState.GREEN, 0), (LightState.YELLOW, 1), (LightState.RED, 2),
                          (LightState.UNKNOWN, 3)):
        light[f[s == state], n[s == state], column] = 1.0
    cw_near = _boxes_overlap(crosswalks, lo, hi)
    ts = timestamp_ns * 1e-9
    final = ego_yaw[-1] if len(ego_yaw) else 0.0
    goal = np.asarray(goal, np.float64) + GOAL_LOOKAHEAD_M * np.array([np.cos(final), np.sin(final)])
    return SceneArrays(ego_xy, ego_yaw, ts, goal, slot, agent_xy, agent_yaw,
                       agent_velocity, agent_category, np.asarray(agent_extent, np.float32).reshape(-1, 2), light,
                       lane_geometry[lane_ids], crosswalks[cw_near],
                       _ego_kinematics(ego_xy, ego_yaw, ts),
                       scene_links(np.zeros((0, 3), np.int32) if lane_links is None else lane_links, lane_ids,
                                   len(lane_has_light)))


def _ego_kinematics(ego_xy: np.ndarray, ego_yaw: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """Ego derivatives by central differences of the stored poses, once per scene."""
    if len(ts) < 2:
        return np.zeros((len(ts), 7))
    vel = np.gradient(ego_xy, ts, axis=0)
    acc = np.gradient(vel, ts, axis=0)
    yaw = np.unwrap(ego_yaw)
    rate = np.gradient(yaw, ts)
    return np.column_stack([vel, acc, yaw, rate, np.gradient(rate, ts)])


def _boxes_overlap(polylines: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    if len(polylines) == 0:
        return np.zeros(0, bool)
    pmin, pmax = polylines.min(axis=1), polylines.max(axis=1)
    return (pmax >= lo).all(axis=1) & (pmin <= hi).all(axis=1)


def ego_perturbation(inputs: dict) -> EgoPerturbation | None:
    """The training samples' ego perturbation (``model.inputs.ego_perturb``), None when off."""
    settings = dict(inputs.get("ego_perturb") or {})
    try:
        perturbation = EgoPerturbation(**settings)
    except TypeError as err:  # an unknown key
        raise InputError(f"model.inputs.ego_perturb: {err}") from None
    if not 0.0 <= perturbation.prob <= 1.0:
        raise InputError(f"model.inputs.ego_perturb.prob must be from 0 to 1, got {perturbation.prob!r}")
    return perturbation if perturbation.prob > 0 else None


def goal_frame(scene: SceneArrays, origin: np.ndarray) -> np.ndarray:
    """Headings (n,) of the goal-oriented frames at the origins (n, 2): x-axis towards the scene goal."""
    to_goal = scene.goal - origin
    return np.arctan2(to_goal[:, 1], to_goal[:, 0])


def frame_headings(scene: SceneArrays, frames: np.ndarray, origin: np.ndarray, cfg: InputSpec) -> np.ndarray:
    """Headings (n,) of the sample frames at the origins (n, 2) of the given frames: towards the goal, or the
    ego's heading (``cfg.frame``)."""
    return goal_frame(scene, origin) if cfg.frame == "goal" else scene.ego_yaw[frames].astype(np.float64)


def frame_features(scene: SceneArrays, frames: np.ndarray, origin: np.ndarray, heading: np.ndarray,
                   cfg: InputSpec) -> dict[str, np.ndarray]:
    """The scene inputs (ego, agents, lanes, crosswalks and their masks) of the given frames, each in its
    own frame (origin (n, 2), heading (n,)); the ego is ``scene``'s (the log's, or the simulated one). With
    ``cfg.raster`` also ``raster`` (C, H, W): the newest frame's BEV image, in its frame."""
    out = {"ego": _ego_features(scene, frames, origin, heading, cfg)}
    out.update(_agent_features(scene, frames, origin, heading, cfg))
    out.update(_lane_features(scene, frames, origin, heading, cfg))
    out.update(_crosswalk_features(scene, origin, heading, cfg))
    if cfg.raster is not None:
        out["raster"] = rasterise(scene, int(frames[-1]), origin[-1], float(heading[-1]), cfg.raster)
    return out


def build_sample(scene: SceneArrays, t: int, cfg: InputSpec, perturb_std: float,
                 rng: np.random.Generator, per_position: bool = False,
                 ego_perturbation: EgoPerturbation | None = None) -> dict[str, np.ndarray]:
    """All arrays of the causal window ending at frame ``t`` (frames before the scene start are masked).
    ``per_position`` adds every window frame's own future in its own frame (``frame_target``,
    ``frame_target_mask``, ``frame_ego_state0``: CCIL-style per-position training; padded frames are zeros).
    ``ego_perturbation`` (training only) may move the ego's pose at frame ``t``: the newest frame, its inputs and
    ``ego_state0`` then see the ego there and its target is the kinematic refit (``_perturb_ego``)."""
    window = t - cfg.causal_interval * np.arange(cfg.causal_len - 1, -1, -1)
    valid = window >= 0
    frames = np.maximum(window, 0)
    noise = rng.normal(0.0, perturb_std, (len(frames), 2)) * (perturb_std > 0)
    logged = scene
    scene, future = _perturb_ego(scene, t, cfg, ego_perturbation, rng)
    origin = scene.ego_xy[frames] + noise
    heading = frame_headings(scene, frames, origin, cfg)
    out = {"frame_mask": valid, **frame_features(scene, frames, origin, heading, cfg)}
    out.update(_targets(scene, t, origin[-1], heading[-1], cfg, future))
    for key in ("agents_mask", "lanes_mask", "crosswalks_mask"):
        out[key] &= valid[:, None]
    for key in ADJACENCY_KEYS if cfg.lane_graph else ():  # padded frames hold no lanes, so no links
        out[key] &= valid[:, None, None]
    if per_position:  # the older frames' futures are the logged ones (they run through the logged frame t)
        frames_out = [_targets(scene, f, o, h, cfg, future) if i == len(frames) - 1 else _targets(logged, f, o, h, cfg)
                      for i, (f, o, h) in enumerate(zip(frames, origin, heading, strict=True))]
        for key, name in (("target", "frame_target"), ("target_mask", "frame_target_mask"),
                          ("ego_state0", "frame_ego_state0")):
            stacked = np.stack([f[key] for f in frames_out])
            out[name] = np.where(valid.reshape((-1,) + (1,) * (stacked.ndim - 1)), stacked, 0).astype(stacked.dtype)
    return out


def _perturb_ego(scene: SceneArrays, t: int, cfg: InputSpec, perturbation: EgoPerturbation | None,
                 rng: np.random.Generator) -> tuple[SceneArrays, np.ndarray | None]:
    """(the scene, the ego's future world poses (T, 3) or None for the logged ones): unchanged unless the
    perturbation draws an offset (and the ego moves enough to drive back); then a copy whose ego at frame t is at
    the perturbed pose (velocity and acceleration turned with it: the same speed along the new heading), and the
    refit future. Only frame t moves (BC-perturb sees no ego history), unless ``past_blend_s`` also bends the
    poses of the frames before it (``blend_past``; their velocities stay the logged ones)."""
    offset = perturbation.draw(rng) if perturbation is not None else None
    if offset is None:
        return scene, None
    future = t + cfg.future_stride * np.arange(1, cfg.future_steps + 1)
    k = scene.ego_kinematics
    speed = float(rotate_into_frames(k[t][None, None, 0:2], np.array([k[t, 4]]))[0, 0, 0])
    refit = perturbed_future(scene.ego_xy, k[:, 4], speed, t, future, scene.timestamp_s, offset, perturbation)
    if refit is None:
        return scene, None
    start, poses = refit
    xy, yaw, kinematics = scene.ego_xy.copy(), scene.ego_yaw.copy(), k.copy()
    if perturbation.past_blend_s > 0:  # the recent past bends towards the perturbed pose (Vector-Chauffeur)
        xy, yaw = blend_past(xy, yaw, scene.timestamp_s, t, offset, perturbation.past_blend_s)
    c, s = np.cos(offset[2]), np.sin(offset[2])
    turn = np.array([[c, -s], [s, c]])
    xy[t], yaw[t] = start[:2], wrap_to_pi(start[2])
    kinematics[t, 0:2], kinematics[t, 2:4] = turn @ k[t, 0:2], turn @ k[t, 2:4]
    kinematics[t, 4] = start[2]
    return replace(scene, ego_xy=xy, ego_yaw=yaw, ego_kinematics=kinematics), poses


def sample_frame(scene: SceneArrays, t: int, cfg: InputSpec) -> tuple[np.ndarray, float]:
    """(origin (2,), heading) of the unperturbed sample frame at frame ``t`` (validation, closed loop, renders)."""
    origin = scene.ego_xy[[t]]
    return origin[0], float(frame_headings(scene, np.array([t]), origin, cfg)[0])


def build_step(scene: SceneArrays, t: int, cfg: InputSpec) -> dict[str, np.ndarray]:
    """The closed-loop input at frame ``t``: the newest frame's scene inputs (L = 1, no perturbation, as in
    validation), ``ego_state0`` and the frame itself (``origin`` (2,), ``heading`` ()) to map plans back."""
    origin, heading = sample_frame(scene, t, cfg)
    return {**frame_features(scene, np.array([t]), origin[None], np.array([heading]), cfg),
            **_ego_step(scene, t, origin, heading)}


def build_ego_step(scene: SceneArrays, t: int, cfg: InputSpec) -> dict[str, np.ndarray]:
    """``build_step`` without the scene inputs: what a policy that reads only the ego's state needs."""
    origin, heading = sample_frame(scene, t, cfg)
    return _ego_step(scene, t, origin, heading)


def _ego_step(scene: SceneArrays, t: int, origin: np.ndarray, heading: float) -> dict[str, np.ndarray]:
    return {"ego_state0": ego_state(scene, t, origin, heading), "origin": origin, "heading": np.float64(heading)}


def _ego_features(scene, frames, origin, heading, cfg) -> np.ndarray:
    if cfg.ego_mode == "history":
        return _ego_history(scene, frames, origin, heading, cfg)
    ego = np.zeros((len(frames), 7), np.float32)
    if cfg.ego_mode == "goal":
        ego[:, 0:2] = to_frames(scene.goal[None, None], origin, heading)[:, 0]
        ego[:, 2] = 1.0
        return ego
    if cfg.ego_mode not in ("full", "position"):
        raise InputError(f"ego_mode must be goal, full or position, got {cfg.ego_mode!r}")
    xy = to_frames(scene.ego_xy[frames][:, None], origin, heading)[:, 0]
    ego[:, 0:2] = xy
    ego[:, 6] = 1.0
    if cfg.ego_mode == "full":
        yaw = scene.ego_yaw[frames] - heading
        ego[:, 2:6] = np.column_stack([np.cos(yaw), np.sin(yaw),
                                       rotate_into_frames(scene.ego_kinematics[frames, None, 0:2], heading)[:, 0]])
    return ego


def _ego_history(scene, frames, origin, heading, cfg) -> np.ndarray:
    """ego_mode history (n, 5 x ego_history): per frame the ego's poses at it and the ``ego_history`` - 1 before
    it, ``future_stride`` frames apart (newest first), each x, y, cos yaw, sin yaw, 1 in the frame; zeros for
    poses before the scene start."""
    past = frames[:, None] - cfg.future_stride * np.arange(cfg.ego_history)[None]  # (n, H)
    seen = past >= 0
    rows = np.maximum(past, 0)
    xy = to_frames(scene.ego_xy[rows], origin, heading)
    yaw = scene.ego_yaw[rows] - heading[:, None]
    poses = np.stack([xy[..., 0], xy[..., 1], np.cos(yaw), np.sin(yaw), np.ones_like(yaw)], axis=-1)
    return (poses * seen[..., None]).reshape(len(frames), -1).astype(np.float32)


def _agent_features(scene, frames, origin, heading, cfg) -> dict[str, np.ndarray]:
    n, h, a = len(frames), cfg.agent_history, cfg.num_agents
    feats = np.zeros((n, a, h, 7), np.float32)
    mask = np.zeros((n, a), bool)
    if scene.slot.shape[1] == 0:
        return {"agents": feats, "agents_mask": mask}
    present = scene.slot[frames] >= 0  # (n, K)
    rows_now = np.where(present, scene.slot[frames], 0)
    dist = np.linalg.norm(scene.agent_xy[rows_now] - scene.ego_xy[frames][:, None], axis=-1)
    dist = np.where(present & (dist <= cfg.agent_radius_m), dist, np.inf)
    order = np.argsort(dist, axis=1, kind="stable")[:, :a]
    chosen_ok = np.isfinite(np.take_along_axis(dist, order, axis=1))
    k = order.shape[1]
    hist_frames = frames[:, None] - np.arange(h - 1, -1, -1)[None, :]  # (n, h), oldest first
    rows = scene.slot[np.maximum(hist_frames, 0)[:, None, :], order[:, :, None]]  # (n, k, h)
    seen = (rows >= 0) & (hist_frames >= 0)[:, None, :] & chosen_ok[:, :, None]
    rows = np.where(seen, rows, 0)
    c, s = np.cos(heading)[:, None, None], np.sin(heading)[:, None, None]
    d = scene.agent_xy[rows] - origin[:, None, None]
    vel = scene.agent_velocity[rows].astype(np.float64)
    yaw = scene.agent_yaw[rows] - heading[:, None, None]
    out = feats[:, :k]  # written in place: x, y, cos yaw, sin yaw, vx, vy, category + 1 (the frame's axes)
    out[..., 0] = c * d[..., 0] + s * d[..., 1]
    out[..., 1] = -s * d[..., 0] + c * d[..., 1]
    out[..., 2], out[..., 3] = np.cos(yaw), np.sin(yaw)
    out[..., 4] = c * vel[..., 0] + s * vel[..., 1]
    out[..., 5] = -s * vel[..., 0] + c * vel[..., 1]
    out[..., 6] = scene.agent_category[rows] + 1.0
    out[~seen] = 0.0
    mask[:, :k] = chosen_ok
    return {"agents": feats, "agents_mask": mask}


def _min_distances(polylines: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(n, N) distance from each frame origin (n, 2) to the nearest point of each polyline (N, P, 2).

    |p - o|^2 = |p|^2 - 2 p.o + |o|^2 as one matrix product (no (n, N, P, 2) temporary), around a local
    reference point so that UTM-sized coordinates keep their precision."""
    ref = origin.mean(axis=0)
    pts = (polylines - ref).reshape(-1, 2)
    o = origin - ref
    d2 = (pts * pts).sum(axis=1)[:, None] - 2.0 * pts @ o.T + (o * o).sum(axis=1)[None]
    return np.sqrt(np.maximum(d2.reshape(polylines.shape[0], polylines.shape[1], -1).min(axis=1), 0.0)).T


def _nearest(dist: np.ndarray, radius: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (n, count) of the polylines nearest each frame origin within ``radius`` (distances (n, N)), and
    their validity."""
    dist = np.where(dist <= radius, dist, np.inf)
    order = np.argsort(dist, axis=1, kind="stable")[:, :count]
    return order, np.isfinite(np.take_along_axis(dist, order, axis=1))


def lane_arrays(chosen: np.ndarray, lights: np.ndarray, ok: np.ndarray, origin: np.ndarray, heading: np.ndarray,
                cfg: InputSpec) -> dict[str, np.ndarray]:
    """The lanes inputs from the chosen lanes' world geometry [n, k, P, 6] and light one-hots [n, k, 4] (``ok``:
    which of the k are real), in each row's frame: the per-scene builder's and ``StepBatch``'s common last step."""
    n, k, p = chosen.shape[0], chosen.shape[1], cfg.lane_points
    feats = np.zeros((n, cfg.num_lanes, p, 10), np.float32)
    mask = np.zeros((n, cfg.num_lanes), bool)
    feats[:, :k, :, :6] = to_frames(chosen.reshape(n, k * p * 3, 2), origin, heading).reshape(n, k, p, 6)
    feats[:, :k, :, 6:] = lights[:, :, None]
    feats[:, :k][~ok] = 0.0
    mask[:, :k] = ok
    return {"lanes": feats, "lanes_mask": mask, "lanes_point_mask": np.repeat(mask[:, :, None], p, axis=2)}


def _lane_features(scene, frames, origin, heading, cfg) -> dict[str, np.ndarray]:
    n = len(frames)
    order, ok = np.zeros((n, 0), np.int64), np.zeros((n, 0), bool)
    if len(scene.lanes):
        order, ok = _nearest(_min_distances(scene.lanes[:, :, 0:2], origin), cfg.lane_radius_m, cfg.num_lanes)
    chosen = scene.lanes[order]  # only the selected lanes are transformed
    lights = np.take_along_axis(scene.light_onehot[frames], order[:, :, None], axis=1)  # (n, k, 4)
    out = lane_arrays(chosen, lights, ok, origin, heading, cfg)
    if cfg.lane_graph:
        out.update(lane_adjacency(scene.lane_links, order, ok, len(scene.lanes), cfg.num_lanes))
    return out


def _crosswalk_features(scene, origin, heading, cfg) -> dict[str, np.ndarray]:
    if not len(scene.crosswalks):
        return crosswalk_arrays(None, None, len(origin), cfg)
    pts = to_frames(scene.crosswalks[None], origin, heading)  # (n, M, Q, 2)
    order, ok = _nearest(_min_distances(scene.crosswalks, origin), cfg.crosswalk_radius_m, cfg.num_crosswalks)
    return crosswalk_arrays(np.take_along_axis(pts, order[:, :, None, None], axis=1), ok, len(origin), cfg)


def crosswalk_arrays(picked: np.ndarray | None, ok: np.ndarray | None, n: int,
                     cfg: InputSpec) -> dict[str, np.ndarray]:
    """The crosswalks inputs of n rows from the chosen rings in each row's frame [n, k, Q, 2] (``ok``: which of the
    k are real; None: no crosswalk near any row): the per-scene builder's and ``StepBatch``'s common last step."""
    q = cfg.crosswalk_points
    feats = np.zeros((n, cfg.num_crosswalks, q, 5), np.float32)
    mask = np.zeros((n, cfg.num_crosswalks), bool)
    if picked is not None:
        k = picked.shape[1]
        step = np.diff(picked, axis=2, append=picked[:, :, :1])
        f = np.concatenate([picked, step, np.ones(picked.shape[:3] + (1,))], axis=-1)
        feats[:, :k] = np.where(ok[:, :, None, None], f, 0.0)
        mask[:, :k] = ok
    return {"crosswalks": feats, "crosswalks_mask": mask,
            "crosswalks_point_mask": np.repeat(mask[:, :, None], q, axis=2)}


def _targets(scene, t, origin, heading, cfg, poses: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The future of frame t in the frame (origin, heading): the logged ego's, or ``poses`` (T, 3) world (the
    refit of a perturbed ego); masked beyond the scene's end either way."""
    future = t + cfg.future_stride * np.arange(1, cfg.future_steps + 1)
    ok = future < scene.num_frames
    idx = np.minimum(future, scene.num_frames - 1)
    if poses is None:
        poses = np.column_stack([scene.ego_xy[idx], scene.ego_kinematics[idx, 4]])
    xy = to_frames(poses[None, :, :2], origin[None], np.array([heading]))[0]
    yaw = np.unwrap(wrap_to_pi(poses[:, 2] - heading))
    target = np.column_stack([xy, yaw]).astype(np.float32)
    target[~ok] = 0.0
    return {"target": target, "target_mask": ok, "ego_state0": ego_state(scene, t, origin, heading)}


def ego_state(scene: SceneArrays, t: int, origin: np.ndarray, heading: float) -> np.ndarray:
    """MPC initial state [x, y, psi, v_x, v_y, psi_dot, a_x, a_y, psi_ddot] at frame t.

    Position and yaw are in the sample frame; velocities and accelerations are in the ego's body frame
    (x along its heading), as the paper's dynamics x_{t+1} = x_t + v_x cos(psi) dt expect.
    """
    k = scene.ego_kinematics[t]
    yaw = np.array([scene.ego_yaw[t]])
    xy = to_frames(scene.ego_xy[t][None, None], origin[None], np.array([heading]))[0, 0]
    v = rotate_into_frames(k[None, None, 0:2], yaw)[0, 0]
    a = rotate_into_frames(k[None, None, 2:4], yaw)[0, 0]
    return np.array([xy[0], xy[1], wrap_to_pi(k[4] - heading), v[0], v[1], k[5], a[0], a[1], k[6]], np.float32)


class StepBatch:
    """``build_step`` for a fixed batch of scenes at once (the closed loop's scenes of a rollout): ``step`` equals
    stacking the per-scene ``build_step`` outputs exactly (the same float operations, vectorised over scenes;
    ``tests/closed_loop/test_step_batch.py``). What a rollout does not change is padded once here: the agent
    tables (each scene's slot rows offset into the concatenated agent arrays), the lanes and their lights, the
    crosswalks, the goals. The ego (and, with reactive agents, the agent arrays ``agent_xy`` / ``agent_yaw`` /
    ``agent_velocity`` here, which the simulator's scenes then view) is read at every step: ``step``'s ego arrays
    [B, F, ...] are the current state of the scenes (padded frames unread)."""

    def __init__(self, scenes: list[SceneArrays], cfg: InputSpec) -> None:
        self.scenes, self.cfg = list(scenes), cfg
        n, frames = len(scenes), max(s.num_frames for s in scenes)
        self.index = np.arange(n)
        self.goal = np.stack([np.asarray(s.goal, np.float64) for s in scenes])
        counts = np.array([len(s.agent_xy) for s in scenes])
        self.agent_offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.agent_xy = np.concatenate([s.agent_xy for s in scenes])
        self.agent_yaw = np.concatenate([s.agent_yaw for s in scenes])
        self.agent_velocity = np.concatenate([s.agent_velocity for s in scenes])
        self.agent_category = np.concatenate([s.agent_category for s in scenes])
        self.slot = np.full((n, frames, max(s.slot.shape[1] for s in scenes)), -1, np.int64)
        for b, s in enumerate(scenes):
            self.slot[b, : s.num_frames, : s.slot.shape[1]] = np.where(s.slot >= 0, s.slot + self.agent_offset[b], -1)
        self.has_agents = len(self.agent_xy) > 0 and self.slot.shape[2] > 0
        self.lanes, self.lane_valid = _padded([s.lanes for s in scenes], (cfg.lane_points, 6))
        self.lanes_xy = np.ascontiguousarray(self.lanes[..., 0:2])
        self.lane_boxes = _bounding_boxes(self.lanes_xy)
        self.light = np.zeros((n, frames, self.lanes.shape[1], 4), np.float32)
        for b, s in enumerate(scenes):
            self.light[b, : s.num_frames, : len(s.lanes)] = s.light_onehot
        self.crosswalks, self.crosswalk_valid = _padded([s.crosswalks for s in scenes], (cfg.crosswalk_points, 2))
        self.crosswalk_boxes = _bounding_boxes(self.crosswalks)

        self.static_agents = True  # False (the simulator's reactive agents): the agent arrays move in the rollout
        self._table = None

    def _agent_rows(self, rows: np.ndarray) -> np.ndarray:
        """(..., 6) float64 x, y, vx, vy, yaw, category of the agent rows ``rows``: one gather from a table made
        once (exact: float32 and int8 widen to float64 without rounding), or four while the agents move."""
        if not self.static_agents:
            return np.concatenate([self.agent_xy[rows], self.agent_velocity[rows].astype(np.float64),
                                   self.agent_yaw[rows][..., None].astype(np.float64),
                                   self.agent_category[rows][..., None].astype(np.float64)], axis=-1)
        if self._table is None:
            self._table = np.column_stack([self.agent_xy, self.agent_velocity.astype(np.float64),
                                           self.agent_yaw.astype(np.float64), self.agent_category.astype(np.float64)])
        return self._table[rows]

    def step(self, frames: np.ndarray, ego_xy: np.ndarray, ego_yaw: np.ndarray, ego_kinematics: np.ndarray,
             scene_inputs: bool = True) -> dict[str, np.ndarray]:
        """Every scene's ``build_step`` at its frame (``frames`` [B]), stacked; without ``scene_inputs`` only
        ``build_ego_step``'s keys. The ego arrays are [B, F, 2], [B, F], [B, F, 7]."""
        cfg, b, t = self.cfg, self.index, np.asarray(frames, np.int64)
        origin = ego_xy[b, t]  # (B, 2)
        if cfg.frame == "goal":
            to_goal = self.goal - origin
            heading = np.arctan2(to_goal[:, 1], to_goal[:, 0])
        else:
            heading = ego_yaw[b, t].astype(np.float64)
        ego = {"ego_state0": self._ego_state(ego_xy[b, t], ego_yaw[b, t], ego_kinematics[b, t], origin, heading),
               "origin": origin, "heading": heading}
        if not scene_inputs:
            return ego
        scene = {"ego": self._ego(t, origin, heading, ego_xy, ego_yaw, ego_kinematics),
                 **self._agents(t, origin, heading, ego_xy), **self._lanes(t, origin, heading),
                 **self._crosswalks(origin, heading)}
        out = {key: value[:, None] for key, value in scene.items()}  # build_step's frame axis (L = 1)
        if cfg.raster is not None:  # the newest frame's only: no frame axis
            out["raster"] = np.stack([rasterise(s, int(f), o, float(h), cfg.raster)
                                      for s, f, o, h in zip(self.scenes, t, origin, heading, strict=True)])
        return {**out, **ego}

    @staticmethod
    def _ego_state(xy, yaw, k, origin, heading) -> np.ndarray:
        """``ego_state`` of every scene (rows of xy (B, 2), yaw (B,), kinematics k (B, 7))."""
        local = to_frames(xy[:, None], origin, heading)[:, 0]
        v = rotate_into_frames(k[:, None, 0:2], yaw)[:, 0]
        a = rotate_into_frames(k[:, None, 2:4], yaw)[:, 0]
        return np.column_stack([local[:, 0], local[:, 1], wrap_to_pi(k[:, 4] - heading), v[:, 0], v[:, 1], k[:, 5],
                                a[:, 0], a[:, 1], k[:, 6]]).astype(np.float32)

    def _ego(self, t, origin, heading, ego_xy, ego_yaw, ego_kinematics) -> np.ndarray:
        cfg, b = self.cfg, self.index
        if cfg.ego_mode == "history":
            past = t[:, None] - cfg.future_stride * np.arange(cfg.ego_history)[None]  # (B, H)
            rows = np.maximum(past, 0)
            xy = to_frames(ego_xy[b[:, None], rows], origin, heading)
            yaw = ego_yaw[b[:, None], rows] - heading[:, None]
            poses = np.stack([xy[..., 0], xy[..., 1], np.cos(yaw), np.sin(yaw), np.ones_like(yaw)], axis=-1)
            return (poses * (past >= 0)[..., None]).reshape(len(t), -1).astype(np.float32)
        ego = np.zeros((len(t), 7), np.float32)
        if cfg.ego_mode == "goal":
            ego[:, 0:2] = to_frames(self.goal[:, None], origin, heading)[:, 0]
            ego[:, 2] = 1.0
            return ego
        if cfg.ego_mode not in ("full", "position"):
            raise InputError(f"ego_mode must be goal, full or position, got {cfg.ego_mode!r}")
        ego[:, 0:2] = to_frames(ego_xy[b, t][:, None], origin, heading)[:, 0]
        ego[:, 6] = 1.0
        if cfg.ego_mode == "full":
            yaw = ego_yaw[b, t] - heading
            ego[:, 2:6] = np.column_stack([np.cos(yaw), np.sin(yaw),
                                           rotate_into_frames(ego_kinematics[b, t][:, None, 0:2], heading)[:, 0]])
        return ego

    def _agents(self, t, origin, heading, ego_xy) -> dict[str, np.ndarray]:
        cfg, b = self.cfg, self.index
        n, h, a = len(t), cfg.agent_history, cfg.num_agents
        feats = np.zeros((n, a, h, 7), np.float32)
        mask = np.zeros((n, a), bool)
        if not self.has_agents:
            return {"agents": feats, "agents_mask": mask}
        now = self.slot[b, t]  # (B, K)
        present = now >= 0
        dist = np.linalg.norm(self.agent_xy[np.where(present, now, 0)] - ego_xy[b, t][:, None], axis=-1)
        dist = np.where(present & (dist <= cfg.agent_radius_m), dist, np.inf)
        order, chosen_ok = _first_finite(dist, a)  # build_step's order, less the columns no scene uses
        k = order.shape[1]
        hist = t[:, None] - np.arange(h - 1, -1, -1)[None, :]  # (B, h), oldest first
        rows = self.slot[b[:, None, None], np.maximum(hist, 0)[:, None, :], order[:, :, None]]  # (B, k, h)
        seen = (rows >= 0) & (hist >= 0)[:, None, :] & chosen_ok[:, :, None]
        agent = self._agent_rows(np.where(seen, rows, 0))  # (B, k, h, 6)
        c, s = np.cos(heading)[:, None, None], np.sin(heading)[:, None, None]
        d = agent[..., 0:2] - origin[:, None, None]
        yaw = agent[..., 4] - heading[:, None, None]
        out = feats[:, :k]
        out[..., 0] = c * d[..., 0] + s * d[..., 1]
        out[..., 1] = -s * d[..., 0] + c * d[..., 1]
        out[..., 2], out[..., 3] = np.cos(yaw), np.sin(yaw)
        out[..., 4] = c * agent[..., 2] + s * agent[..., 3]
        out[..., 5] = -s * agent[..., 2] + c * agent[..., 3]
        out[..., 6] = agent[..., 5] + 1.0
        out[~seen] = 0.0
        mask[:, :k] = chosen_ok
        return {"agents": feats, "agents_mask": mask}

    def _lanes(self, t, origin, heading) -> dict[str, np.ndarray]:
        cfg, b = self.cfg, self.index
        dist = _point_distances(self.lanes_xy, self.lane_valid, self.lane_boxes, origin, cfg.lane_radius_m)
        order, ok = _first_finite(np.where(dist <= cfg.lane_radius_m, dist, np.inf), cfg.num_lanes)
        out = lane_arrays(self.lanes[b[:, None], order], self.light[b, t][b[:, None], order], ok, origin, heading, cfg)
        if cfg.lane_graph:
            graphs = [lane_adjacency(s.lane_links, order[i: i + 1], ok[i: i + 1], len(s.lanes), cfg.num_lanes)
                      for i, s in enumerate(self.scenes)]
            out.update({key: np.concatenate([g[key] for g in graphs]) for key in ADJACENCY_KEYS})
        return out

    def _crosswalks(self, origin, heading) -> dict[str, np.ndarray]:
        cfg, b = self.cfg, self.index
        if not self.crosswalks.shape[1]:
            return crosswalk_arrays(None, None, len(origin), cfg)
        dist = _point_distances(self.crosswalks, self.crosswalk_valid, self.crosswalk_boxes, origin,
                                cfg.crosswalk_radius_m)
        order, ok = _first_finite(np.where(dist <= cfg.crosswalk_radius_m, dist, np.inf), cfg.num_crosswalks)
        return crosswalk_arrays(to_frames(self.crosswalks[b[:, None], order], origin, heading), ok, len(origin), cfg)


def _padded(polylines: list[np.ndarray], shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per-scene polylines (N_b, *shape) padded into (B, max N_b, *shape) zeros, and which are real (B, N)."""
    width = max(len(p) for p in polylines)
    shape = next((p.shape[1:] for p in polylines if len(p)), shape)
    out = np.zeros((len(polylines), width, *shape))
    valid = np.zeros((len(polylines), width), bool)
    for b, p in enumerate(polylines):
        out[b, : len(p)] = p
        valid[b, : len(p)] = True
    return out, valid


def _bounding_boxes(polylines: np.ndarray) -> np.ndarray:
    """(B, N, 4) x min, y min, x max, y max of polylines (B, N, P, 2)."""
    return np.concatenate([polylines.min(axis=2), polylines.max(axis=2)], axis=-1)


def _point_distances(polylines: np.ndarray, valid: np.ndarray, boxes: np.ndarray, origin: np.ndarray,
                     radius: float) -> np.ndarray:
    """(B, N) ``_min_distances`` of each scene's polylines (B, N, P, 2) from its own origin (B, 2), for the ones
    whose bounding box comes within ``radius`` (+ 1 m) of it; inf for the others (farther than ``radius``) and the
    padding. One origin per scene makes ``_min_distances``' reference point the origin itself, so its
    |p|^2 - 2 p.o + |o|^2 is |p - o|^2 exactly (o = 0): the same numbers."""
    gap = np.maximum(boxes[..., 0:2] - origin[:, None], 0.0) + np.maximum(origin[:, None] - boxes[..., 2:4], 0.0)
    scene, row = np.nonzero(valid & ((gap * gap).sum(axis=-1) <= (radius + 1.0) ** 2))
    d = polylines[scene, row] - origin[scene][:, None]  # (C, P, 2)
    dist = np.full(valid.shape, np.inf)
    dist[scene, row] = np.sqrt(np.maximum((d * d).sum(axis=-1).min(axis=1), 0.0))
    return dist


def _first_finite(dist: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``_nearest``'s order and validity (distances already inf beyond the radius), cut to the columns some
    scene fills: the finite ones come first, so the columns after the most any scene has are all invalid (their
    features are zeros either way)."""
    order = np.argsort(dist, axis=1, kind="stable")[:, :count]
    ok = np.isfinite(np.take_along_axis(dist, order, axis=1))
    used = int(ok.sum(axis=1).max(initial=0))
    return order[:, :used], ok[:, :used]


def build_steps(scenes: list[SceneArrays], frames, cfg: InputSpec, scene_inputs: bool = True) -> dict:
    """``build_step`` of each scene at its frame, stacked (one ``StepBatch`` call: tests, one-off batches)."""
    ego_xy, _ = _padded([s.ego_xy for s in scenes], (2,))
    ego_yaw, _ = _padded([s.ego_yaw[:, None] for s in scenes], (1,))
    kinematics, _ = _padded([s.ego_kinematics for s in scenes], (7,))
    return StepBatch(scenes, cfg).step(np.asarray(frames), ego_xy, ego_yaw[..., 0], kinematics, scene_inputs)

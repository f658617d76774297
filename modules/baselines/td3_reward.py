"""TD3+BC's transitions and driving reward (docs/baselines.md, "TD3+BC"), built from a two-frame batch.

The datamodule's causal window of two frames one plan step apart (``causal_len: 2``, ``causal_interval`` = the
frames per 0.2 s step) with per-position targets is a transition: frame 0 is the state s (at t - 0.2 s), its own
logged future (``frame_target[:, 0]``) the action a, frame 1 the next state s' (at t). The reward scores the
action over its first step, from what the batch holds in the logs:

- progress: metres along the logged path (the polyline from the ego through the logged future of s) of the
  action's first-step position, projected on it;
- off-route: ``offroute_penalty`` when that position is more than ``offroute_m`` from the path (the platform's
  lateral off-road definition, docs/evaluation.md);
- collision: ``collision_penalty`` when the ego's footprint at the action's first pose overlaps a logged agent's
  box at that time (the agents of s', whose newest history frame is that time); a collision is terminal.

The batch carries no agent extents, so an agent's box is a nominal size for its category (``agent_sizes``).

Perturbed transitions (``TransitionConfig``, the model config's ``transitions``): a share of the rows is replaced by
a transition from a state off the log, built from the same two frames: s is frame 0 seen from the ego moved by
BC-perturb's offsets (``core/perturbation.py``: the scene re-expressed in the moved ego's frame), the action
its kinematic refit back to the logged path (BC-perturb's target), s' frame 1 seen from the action's first pose
(the logged world at t around the ego where the action put it, its velocity the step's backward difference, as the
closed-loop simulator's). A share of those rows ("noisy") takes the refit moved sideways by N(0, noise_lateral_std_m)
instead: an action that leaves the path, whose first step is off-route where it lands beyond ``offroute_m``.
With ``perturbed_fraction: 0`` the transitions are the logged ones, bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from core.errors import InputError
from core.geometry import to_frame
from core.perturbation import EgoPerturbation, LoggedPath, offset_pose, refit_future
from modules.batch import SCENE_KEYS, PhysVarMixBatch
from modules.metrics.boxes import boxes_intersect, footprint_boxes
from modules.metrics.closed_loop import distance_to_polyline

# A perturbed state's route runs on straight this far behind the logged start (an ego moved behind it progresses).
ROUTE_BEHIND_M = 200.0
# Agent feature columns (pipelines/features.py): x, y, cos yaw, sin yaw, vx, vy, category + 1 (0 = not seen).
CATEGORY_COLUMN = 6


@dataclass(frozen=True)
class RewardConfig:
    """The reward's terms (the model config's ``reward`` section) and the ego footprint (``conf/footprint``)."""

    ego_length: float
    ego_width: float
    centre_offset: float = 0.0  # the pose is this far behind the box centre (nuPlan's rear axle)
    collision_penalty: float = 10.0
    offroute_penalty: float = 2.0
    offroute_m: float = 2.0
    # length, width (m) by category: vehicle, pedestrian, cyclist (core.scene.Category)
    agent_sizes: Sequence[Sequence[float]] = field(default=((4.5, 1.9), (0.6, 0.6), (1.8, 0.7)))

    @classmethod
    def from_config(cls, reward: Mapping, footprint: Mapping) -> RewardConfig:
        try:
            return cls(ego_length=footprint["length"], ego_width=footprint["width"],
                       centre_offset=footprint.get("centre_offset", 0.0), **reward)
        except TypeError as err:  # an unknown key
            raise InputError(f"model.reward: {err}") from None


@dataclass(frozen=True)
class TransitionConfig:
    """The model config's ``transitions``: which rows of a batch become perturbed transitions (docs/baselines.md)."""

    perturbed_fraction: float = 0.0  # share of the eligible rows (valid, the logged ego travels min_travel_m)
    noisy_fraction: float = 0.0  # share of the perturbed rows whose action is the refit moved sideways ...
    noise_lateral_std_m: float = 2.0  # ... by N(0, this^2) metres in s's frame (every step)
    step_s: float = 0.2  # the plan step: the refit's dt and s''s backward-difference velocity
    perturb: EgoPerturbation = EgoPerturbation(prob=1.0)  # BC-perturb's offsets and refit (prob unused)

    @classmethod
    def from_config(cls, settings: Mapping | None) -> TransitionConfig:
        settings = dict(settings or {})
        try:
            perturb = EgoPerturbation(**{"prob": 1.0, **dict(settings.pop("perturb", None) or {})})
            cfg = cls(perturb=perturb, **settings)
        except TypeError as err:  # an unknown key
            raise InputError(f"model.transitions: {err}") from None
        for name in ("perturbed_fraction", "noisy_fraction"):
            if not 0.0 <= getattr(cfg, name) <= 1.0:
                raise InputError(f"model.transitions.{name} must be from 0 to 1, got {getattr(cfg, name)!r}")
        return cfg


# Transitions.kind: a logged transition, a perturbed start with its refit, a perturbed start with a noisy action.
LOGGED, PERTURBED, NOISY = 0, 1, 2


@dataclass
class Transitions:
    """One (s, a, r, s', done) per batch row; ``valid`` rows only enter the losses."""

    state: dict[str, Tensor]  # the scene inputs of s (SCENE_KEYS without the frame axis)
    next_state: dict[str, Tensor]  # of s'
    action: Tensor  # [B, T, 3] the logged future of s, in s's frame (metres, radians)
    reward: Tensor  # [B]
    done: Tensor  # [B] 1.0 where the transition ends the episode (a collision)
    valid: Tensor  # bool [B]: s is inside the scene and its logged future is complete
    terms: dict[str, Tensor]  # the reward's parts per row: progress_m, offroute, collision
    kind: Tensor | None = None  # long [B]: LOGGED, PERTURBED or NOISY (None: every row logged)
    origin: Tensor | None = None  # [B, 3]: s's ego (its frame) in frame 0's coordinates (0 where logged)

    @property
    def demonstrated(self) -> Tensor:
        """bool [B]: the valid rows whose action is a demonstration (logged or refit), the actor's rows."""
        return self.valid if self.kind is None else self.valid & (self.kind != NOISY)


def transitions(batch: PhysVarMixBatch, cfg: RewardConfig, tcfg: TransitionConfig | None = None,
                generator: torch.Generator | None = None) -> Transitions:
    """The batch's transitions (frame 0 -> frame 1 of the window), rewarded for their logged actions; with a
    ``tcfg.perturbed_fraction`` above 0 that share of the eligible rows replaced by perturbed transitions
    (``perturbed_transitions``, random draws from ``generator``)."""
    logged = logged_transitions(batch, cfg)
    if tcfg is None or tcfg.perturbed_fraction <= 0.0:
        return logged
    return perturbed_transitions(batch, logged, cfg, tcfg, generator)


def logged_transitions(batch: PhysVarMixBatch, cfg: RewardConfig) -> Transitions:
    """The batch's logged transitions (frame 0 -> frame 1 of the window), rewarded for their logged actions."""
    if "frame_target" not in batch or batch["frame_mask"].shape[1] != 2:
        raise InputError("TD3+BC trains on transitions: a window of 2 frames (model.inputs.causal_len: 2) with "
                         "per-frame targets (datamodule.train_aggregation: per_position)")
    action = batch["frame_target"][:, 0]
    valid = batch["frame_mask"][:, 0] & batch["frame_target_mask"][:, 0].all(dim=1)
    state = {key: batch[key][:, 0] for key in SCENE_KEYS}
    next_state = {key: batch[key][:, 1] for key in SCENE_KEYS}
    reward, collided, terms = action_reward(action, batch["frame_ego_state0"][:, 0, :2], action[..., :2],
                                            action[:, 0], next_state["agents"], next_state["agents_mask"], cfg)
    return Transitions(state, next_state, action, reward, collided.to(reward.dtype), valid, terms)


def action_reward(action: Tensor, start: Tensor, path: Tensor, next_frame: Tensor, agents: Tensor,
                  agents_mask: Tensor, cfg: RewardConfig, here: Tensor | None = None,
                  start_yaw: Tensor | None = None) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """(reward [N], collided bool [N], its terms) of actions [N, T, 3] (in the state's frame) over their first
    step. ``start`` [N, 2] the ego's position and ``path`` [N, T, 2] its logged future (the route), both in that
    frame; ``next_frame`` [N, 3] the next state's frame (origin, heading) in it; ``agents`` [N, A, H, 7] and
    ``agents_mask`` [N, A] the next state's agents, in its frame, their newest history frame at the step's time.
    ``here`` [N, 2] (a perturbed state's ego, off the route's start) with the route's ``start_yaw`` [N]: the route
    runs on straight behind its start (``ROUTE_BEHIND_M``, as ``perturbation.LoggedPath``) and progress is counted
    from ``here``'s projection on it."""
    first = action[:, 0]
    route = torch.cat([start[:, None], path], dim=1)
    if here is not None:
        back = torch.stack([torch.cos(start_yaw), torch.sin(start_yaw)], dim=-1).to(start.dtype)
        route = torch.cat([(start - ROUTE_BEHIND_M * back)[:, None], route], dim=1)
    on = torch.ones(route.shape[:2], dtype=torch.bool, device=route.device)
    progress = path_progress(first[:, :2], route)
    if here is not None:
        progress = progress - path_progress(here, route)
    offroute = distance_to_polyline(first[:, None, :2], route, on)[:, 0] > cfg.offroute_m
    pose = to_frame(first[:, None], next_frame)[:, 0]
    collided = collides(pose, agents, agents_mask, cfg)
    reward = progress - cfg.offroute_penalty * offroute - cfg.collision_penalty * collided
    return reward, collided, {"progress_m": progress, "offroute": offroute.float(), "collision": collided.float()}


def path_progress(points: Tensor, path: Tensor) -> Tensor:
    """[N]: the arc length (m) along each polyline path [N, F, 2] at the projection of its point [N, 2] on the
    nearest segment (0 before the start, the path's length beyond its end)."""
    start, along = path[:, :-1], path[:, 1:] - path[:, :-1]
    length = along.norm(dim=-1)  # [N, S]
    offset = points[:, None] - start
    share = ((offset * along).sum(-1) / length.square().clamp_min(1e-12)).clamp(0.0, 1.0)
    distance = (offset - share[..., None] * along).norm(dim=-1)
    nearest = distance.argmin(dim=1, keepdim=True)
    before = torch.cumsum(length, dim=1) - length  # the arc length at each segment's start
    return (before + share * length).gather(1, nearest)[:, 0]


def collides(pose: Tensor, agents: Tensor, agents_mask: Tensor, cfg: RewardConfig) -> Tensor:
    """bool [N]: the ego footprint at pose [N, 3] overlaps the box of an agent seen at its newest history frame
    (agents [N, A, H, 7], agents_mask [N, A], the same frame as the pose), sized by its category."""
    now = agents[:, :, -1]
    seen = agents_mask & (now[..., CATEGORY_COLUMN] > 0)
    sizes = torch.tensor(cfg.agent_sizes, dtype=now.dtype, device=now.device)
    category = (now[..., CATEGORY_COLUMN].round().long() - 1).clamp(0, len(sizes) - 1)
    boxes = torch.cat([now[..., 0:2], torch.atan2(now[..., 3], now[..., 2])[..., None], sizes[category]], dim=-1)
    ego = footprint_boxes(pose, cfg.ego_length, cfg.ego_width, cfg.centre_offset)
    return (boxes_intersect(ego[:, None], boxes) & seen).any(dim=1)


def _points_into(xy: Tensor, pose: Tensor) -> Tensor:
    """Points [N, ..., 2] into the frames pose [N, 3] (origin x, y, x-axis yaw) of their rows."""
    shape = (len(pose),) + (1,) * (xy.ndim - 2)
    c, s = torch.cos(pose[:, 2]).reshape(shape), torch.sin(pose[:, 2]).reshape(shape)
    d = xy - pose[:, :2].reshape(shape + (2,))
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def _vectors_into(v: Tensor, pose: Tensor) -> Tensor:
    """Vectors [N, ..., 2] into the axes of the frames pose [N, 3] (no translation)."""
    return _points_into(v, torch.cat([torch.zeros_like(pose[:, :2]), pose[:, 2:]], dim=1))


def reframe(frame: Mapping[str, Tensor], pose: Tensor, ego_velocity: Tensor) -> dict[str, Tensor]:
    """The scene inputs of one frame (SCENE_KEYS, rows [N, ...], ``ego_mode: full`` in an ego frame) seen by an ego
    at pose [N, 3] (in the frame's coordinates) moving at ``ego_velocity`` [N, 2] (the frame's axes): every
    agent's, lane's and crosswalk's features moved into the pose's frame (positions translated and rotated,
    headings, velocities and directions rotated; the same entities, padding and masks unchanged) and the ego
    vector x, y, cos yaw, sin yaw, vx, vy, 1 of an ego at the new frame's origin. ``features._perturb_ego``
    builds the same scene from the map (up to which entities are the nearest: those of the unmoved ego here)."""
    pose = pose.double()
    out = dict(frame)
    agents = frame["agents"].double()
    moved = agents.clone()
    moved[..., 0:2] = _points_into(agents[..., 0:2], pose)
    moved[..., 2:4] = _vectors_into(agents[..., 2:4], pose)  # (cos, sin) of the heading turned by -yaw
    moved[..., 4:6] = _vectors_into(agents[..., 4:6], pose)
    seen = frame["agents_mask"][..., None] & (agents[..., CATEGORY_COLUMN] > 0)
    out["agents"] = torch.where(seen[..., None], moved, agents).to(frame["agents"].dtype)
    lanes = frame["lanes"].double()
    moved = lanes.clone()
    moved[..., 0:6] = _points_into(lanes[..., 0:6].unflatten(-1, (3, 2)), pose).flatten(-2)
    on = frame["lanes_mask"][..., None] & frame["lanes_point_mask"]
    out["lanes"] = torch.where(on[..., None], moved, lanes).to(frame["lanes"].dtype)
    cross = frame["crosswalks"].double()
    moved = cross.clone()
    moved[..., 0:2] = _points_into(cross[..., 0:2], pose)
    moved[..., 2:4] = _vectors_into(cross[..., 2:4], pose)
    on = frame["crosswalks_mask"][..., None] & frame["crosswalks_point_mask"]
    out["crosswalks"] = torch.where(on[..., None], moved, cross).to(frame["crosswalks"].dtype)
    ego = torch.zeros_like(frame["ego"], dtype=torch.float64)
    ego[:, 2] = ego[:, 6] = 1.0
    ego[:, 4:6] = _vectors_into(ego_velocity.double()[:, None], pose)[:, 0]
    out["ego"] = ego.to(frame["ego"].dtype)
    return out


def perturbed_transitions(batch: PhysVarMixBatch, logged: Transitions, cfg: RewardConfig, tcfg: TransitionConfig,
                          generator: torch.Generator | None = None) -> Transitions:
    """``logged`` with round(perturbed_fraction x eligible) of its eligible rows (valid, the logged ego travelling
    at least ``perturb.min_travel_m`` over the action: a stopped ego is not perturbed, as BC-perturb's) replaced by
    perturbed transitions, round(noisy_fraction x those) of them noisy; the rows drawn at random (``generator``).
    All in frame 0's coordinates: the logged ego P0 at the origin, its logged future a [T, 3]:

    - s: frame 0 seen from O = P0 moved by BC-perturb's (longitudinal, lateral, yaw) offsets (the normal stds of
      ``perturb``), the ego at the logged speed turned with the yaw offset (``features._perturb_ego``'s rule);
    - the action: ``refit_future`` from O at the logged speed along the logged path (P0, a) at the plan steps,
      in O's frame (its yaw unwrapped); noisy rows: every step moved by d ~ N(0, noise_lateral_std_m^2) along
      O's lateral axis;
    - s': frame 1 (seen from the logged pose a[0]) seen from the action's first pose F1, moving at
      (F1 - O) / step_s (the simulator's backward difference);
    - the reward: ``action_reward`` on the logged route in O's frame, progress counted from O's projection."""
    valid = logged.valid
    start_pose = batch["frame_ego_state0"][:, 0, :3].double()
    future = logged.action.double()
    route_xy = torch.cat([start_pose[:, None, :2], future[..., :2]], dim=1)
    travel = (route_xy[:, 1:] - route_xy[:, :-1]).norm(dim=-1).sum(dim=1)
    eligible = torch.nonzero(valid & (travel >= tcfg.perturb.min_travel_m)).flatten()
    count = int(round(tcfg.perturbed_fraction * len(eligible)))
    kind = torch.full_like(valid, LOGGED, dtype=torch.long)
    if count == 0:
        return Transitions(logged.state, logged.next_state, logged.action, logged.reward, logged.done, valid,
                           logged.terms, kind, torch.zeros(len(valid), 3, dtype=logged.action.dtype,
                                                           device=valid.device))
    rows = eligible[torch.randperm(len(eligible), generator=generator)[:count]].to(valid.device)
    noisy = int(round(tcfg.noisy_fraction * count))
    p = tcfg.perturb
    stds = torch.tensor([p.longitudinal_std, p.lateral_std, p.yaw_std], dtype=torch.float64)
    offsets = torch.randn(count, 3, generator=generator, dtype=torch.float64) * stds
    shifts = torch.zeros(count, dtype=torch.float64)
    shifts[:noisy] = torch.randn(noisy, generator=generator, dtype=torch.float64) * tcfg.noise_lateral_std_m
    speed = batch["frame_ego_state0"][rows, 0, 3].double().cpu().numpy()
    steps = future.shape[1]
    starts, poses = np.zeros((count, 3)), np.zeros((count, steps, 3))
    for i, row in enumerate(rows.tolist()):
        p0 = start_pose[row].cpu().numpy()
        starts[i] = offset_pose(p0, offsets[i].numpy())
        path = LoggedPath(route_xy[row].cpu().numpy(), float(p0[2]))
        poses[i] = refit_future(starts[i], float(speed[i]), path, np.arange(1, steps + 1),
                                np.full(steps, tcfg.step_s), p).poses
    device = valid.device
    o, poses, shifts = (torch.as_tensor(x, dtype=torch.float64, device=device) for x in (starts, poses, shifts))
    lateral = torch.stack([-torch.sin(o[:, 2]), torch.cos(o[:, 2])], dim=-1)  # O's lateral axis
    poses[..., :2] += shifts[:, None, None] * lateral[:, None]
    action = torch.cat([_points_into(poses[..., :2], o), (poses[..., 2] - o[:, None, 2])[..., None]], dim=-1)
    first = poses[:, 0]
    logged_first = future[rows, 0]  # frame 1's origin
    state0 = {key: batch[key][rows, 0] for key in SCENE_KEYS}
    state1 = {key: batch[key][rows, 1] for key in SCENE_KEYS}
    v0 = batch["ego"][rows, 0, 4:6].double()  # the logged velocity, frame 0's axes
    c, s = torch.cos(offsets[:, 2]).to(device), torch.sin(offsets[:, 2]).to(device)
    turned = torch.stack([c * v0[:, 0] - s * v0[:, 1], s * v0[:, 0] + c * v0[:, 1]], dim=-1)
    state = reframe(state0, o, turned)
    in_frame1 = to_frame(first[:, None], logged_first)[:, 0]
    velocity1 = _vectors_into(((first[:, :2] - o[:, :2]) / tcfg.step_s)[:, None], logged_first)[:, 0]
    next_state = reframe(state1, in_frame1, velocity1)
    start = _points_into(start_pose[rows, None, :2], o)[:, 0]
    path = _points_into(future[rows, :, :2], o)
    dtype = logged.action.dtype
    reward, collided, terms = action_reward(action.to(dtype), start.to(dtype), path.to(dtype), action[:, 0].to(dtype),
                                            next_state["agents"], next_state["agents_mask"], cfg,
                                            here=torch.zeros_like(start, dtype=dtype),
                                            start_yaw=(start_pose[rows, 2] - o[:, 2]).to(dtype))
    kind[rows] = PERTURBED
    kind[rows[:noisy]] = NOISY

    def put(whole: Tensor, part: Tensor) -> Tensor:
        out = whole.clone()
        out[rows] = part.to(whole.dtype)
        return out

    return Transitions({k: put(v, state[k]) for k, v in logged.state.items()},
                       {k: put(v, next_state[k]) for k, v in logged.next_state.items()},
                       put(logged.action, action), put(logged.reward, reward),
                       put(logged.done, collided.to(dtype)), valid,
                       {k: put(v, terms[k]) for k, v in logged.terms.items()}, kind,
                       put(torch.zeros(len(valid), 3, dtype=dtype, device=device), o))

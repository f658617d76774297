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
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from modules.batch import SCENE_KEYS, PhysVarMixBatch
from modules.geometry import to_frame
from modules.metrics.boxes import boxes_intersect, footprint_boxes
from modules.metrics.closed_loop import distance_to_polyline
from pipelines.errors import InputError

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
    # length, width (m) by category: vehicle, pedestrian, cyclist (pipelines.scene.Category)
    agent_sizes: Sequence[Sequence[float]] = field(default=((4.5, 1.9), (0.6, 0.6), (1.8, 0.7)))

    @classmethod
    def from_config(cls, reward: Mapping, footprint: Mapping) -> RewardConfig:
        try:
            return cls(ego_length=footprint["length"], ego_width=footprint["width"],
                       centre_offset=footprint.get("centre_offset", 0.0), **reward)
        except TypeError as err:  # an unknown key
            raise InputError(f"model.reward: {err}") from None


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


def transitions(batch: PhysVarMixBatch, cfg: RewardConfig) -> Transitions:
    """The batch's transitions (frame 0 -> frame 1 of the window), rewarded for their logged actions."""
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
                  agents_mask: Tensor, cfg: RewardConfig) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """(reward [N], collided bool [N], its terms) of actions [N, T, 3] (in the state's frame) over their first
    step. ``start`` [N, 2] the ego's position and ``path`` [N, T, 2] its logged future (the route), both in that
    frame; ``next_frame`` [N, 3] the next state's frame (origin, heading) in it; ``agents`` [N, A, H, 7] and
    ``agents_mask`` [N, A] the next state's agents, in its frame, their newest history frame at the step's time."""
    first = action[:, 0]
    route = torch.cat([start[:, None], path], dim=1)
    on = torch.ones(route.shape[:2], dtype=torch.bool, device=route.device)
    progress = path_progress(first[:, :2], route)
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

"""The batch contract between the datamodule and the model.

Every tensor is float32 unless marked bool, expressed per causal frame in that frame's ego-perturbed
goal-oriented coordinate system (docs: /shared/reference/baselines-and-conventions.md). Masks are True
where the entry is valid. B = batch, L = causal_len (oldest frame first, newest last), A/P/C =
agents/lanes/crosswalks, H = agent history frames, Q/R = points per lane/crosswalk, T = future steps.

The features themselves are pipelines/features.py's (docs/shards.md). The model reads the widths from
`core.contract.InputSpec` and assumes no layout inside a feature vector (except UrbanDriver's unroll, which re-expresses
the point and direction columns: modules/baselines/unroll.py); ego dropout zeroes the whole ego vector.
The MPC state `ego_state0` follows the paper's dynamics: v_x, a_x are along the ego's heading (longitudinal),
v_y, a_y across it (x_{t+1} = x_t + v_x cos(psi) dt).
"""

from __future__ import annotations

from typing import NotRequired, TypedDict

import torch
from torch import Tensor

from core.contract import STATE_DIM, InputSpec


class PhysVarMixBatch(TypedDict):
    """Input of `PhysVarMix.forward`; shapes as documented per key."""

    ego: Tensor  # [B, L, ego_dim]
    agents: Tensor  # [B, L, A, H, agent_feat_dim]
    agents_mask: Tensor  # bool [B, L, A]
    lanes: Tensor  # [B, L, P, Q, lane_feat_dim]
    lanes_mask: Tensor  # bool [B, L, P]
    lanes_point_mask: Tensor  # bool [B, L, P, Q]
    crosswalks: Tensor  # [B, L, C, R, cross_feat_dim]
    crosswalks_mask: Tensor  # bool [B, L, C]
    crosswalks_point_mask: Tensor  # bool [B, L, C, R]
    frame_mask: Tensor  # bool [B, L]; False for frames before the scene start (padding); the newest is valid
    target: Tensor  # [B, T, 3] future (x, y, yaw) of the ego in the newest frame
    target_mask: Tensor  # bool [B, T]
    ego_state0: Tensor  # [B, 9] MPC state at step 0 in the newest frame (v, a along / across the heading)
    # Per-position training only (causal.train_aggregation = per_position): every frame's own future, in its
    # own frame; frame_target[:, -1] equals target.
    frame_target: NotRequired[Tensor]  # [B, L, T, 3]
    frame_target_mask: NotRequired[Tensor]  # bool [B, L, T]
    frame_ego_state0: NotRequired[Tensor]  # [B, L, 9]
    raster: NotRequired[Tensor]  # uint8 [B, C, H, W] the newest frame's BEV raster (model.inputs.raster set)


SCENE_KEYS = (
    "ego",
    "agents",
    "agents_mask",
    "lanes",
    "lanes_mask",
    "lanes_point_mask",
    "crosswalks",
    "crosswalks_mask",
    "crosswalks_point_mask",
)


# With ``InputSpec.lane_graph``: bool [B, L, P, P] each, [b, l, i, j] True when lane j is lane i's successor
# (predecessor, left neighbour, right neighbour); pipelines/lane_graph.py builds them.
LANE_GRAPH_KEYS = ("lane_successor", "lane_predecessor", "lane_left", "lane_right")


def select_targets(batch: PhysVarMixBatch, per_position: bool) -> tuple[Tensor, Tensor, Tensor]:
    """(target [N, T, 3], target_mask [N, T], ego_state0 [N, 9]) aligned with the model's prediction rows:
    N = B for newest-frame prediction, N = B * L (frame-major within a sample) for per-position training."""
    if not per_position:
        return batch["target"], batch["target_mask"], batch["ego_state0"]
    if "frame_target" not in batch:
        raise KeyError("per-position training needs frame_target, frame_target_mask and frame_ego_state0")
    return (
        batch["frame_target"].flatten(0, 1),
        batch["frame_target_mask"].flatten(0, 1),
        batch["frame_ego_state0"].flatten(0, 1),
    )


def random_batch(
    spec: InputSpec, batch_size: int, generator: torch.Generator | None = None, per_position: bool = False
) -> PhysVarMixBatch:
    """Random tensors honouring the contract, with padded entities, points, frames and target steps: for tests
    and smoke runs on CPU."""
    g = generator
    b, length, steps = batch_size, spec.causal_len, spec.future_steps

    def normal(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=g)

    starts = torch.randint(0, length, (b,), generator=g)  # scene start inside the window; the newest is valid
    frame_mask = torch.arange(length)[None] >= starts[:, None]

    def valid(*shape: int, p: float = 0.8) -> Tensor:
        return torch.rand(*shape, generator=g) < p

    def entities(count: int, p: float = 0.8) -> Tensor:
        """Random entity validity per frame; padded frames hold no entity."""
        return valid(b, length, count, p=p) & frame_mask[..., None]

    speed = 10.0 * torch.rand(b, 1, generator=g)  # a gentle left curve at constant speed, 0.2 s steps
    distance = speed * 0.2 * torch.arange(1, steps + 1)
    target = torch.stack([distance, 0.005 * distance.square(), 0.01 * distance], dim=-1)
    target = target + 0.1 * normal(b, steps, 3)
    ego_state0 = torch.zeros(b, STATE_DIM)
    ego_state0[:, 3] = speed[:, 0]
    batch: PhysVarMixBatch = {
        "ego": normal(b, length, spec.ego_dim),
        "agents": normal(b, length, spec.num_agents, spec.agent_history, spec.agent_feat_dim),
        "agents_mask": entities(spec.num_agents),
        "lanes": normal(b, length, spec.num_lanes, spec.lane_points, spec.lane_feat_dim),
        "lanes_mask": entities(spec.num_lanes),
        "lanes_point_mask": valid(b, length, spec.num_lanes, spec.lane_points),
        "crosswalks": normal(b, length, spec.num_crosswalks, spec.crosswalk_points, spec.cross_feat_dim),
        "crosswalks_mask": entities(spec.num_crosswalks, p=0.5),
        "crosswalks_point_mask": valid(b, length, spec.num_crosswalks, spec.crosswalk_points),
        "frame_mask": frame_mask,
        "target": target,
        "target_mask": valid(b, steps, p=0.9),
        "ego_state0": ego_state0,
    }
    if per_position:
        frame_target = target[:, None].expand(b, length, steps, 3) + 0.1 * normal(b, length, steps, 3)
        batch["frame_target"] = torch.cat([frame_target[:, :-1], target[:, None]], dim=1)
        batch["frame_target_mask"] = torch.cat(
            [valid(b, length - 1, steps, p=0.9), batch["target_mask"][:, None]], 1
        )
        batch["frame_ego_state0"] = ego_state0[:, None].expand(b, length, STATE_DIM).clone()
    return batch

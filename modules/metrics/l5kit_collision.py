"""l5kit's closed-loop collision accounting, beside the paper's Collision % (``CollisionRate``).

Our own writing of the rules in woven-planet/l5kit (docs/evaluation.md, "l5kit's collision accounting"):

- the per-frame rule: ``detect_collision`` in l5kit/l5kit/evaluation/metrics.py, with ``within_range``,
  ``_get_bounding_box`` and ``_get_sides`` in l5kit/l5kit/planning/utils.py;
- the agent filter: ``SimulationDataset.__init__`` (``disable_new_agents``) and ``_filter_agents`` in
  l5kit/l5kit/simulation/dataset.py, under the closed-loop notebooks' ``SimulationConfig(disable_new_agents=True,
  distance_th_close=50, start_frame_index=0)`` (examples/planning/closed_loop_test.ipynb);
- the validators: ``DisplacementErrorL2Metric``, ``DistanceToRefTrajectoryMetric`` and the ``Collision*Metric``s in
  l5kit/l5kit/cle/metrics.py under ``RangeValidator`` (l5kit/l5kit/cle/validators.py) with the notebook's
  ``max_value`` 30, 4, 0, 0, 0;
- the accounting: ``EvaluationPlan.process_interventions`` in l5kit/l5kit/cle/closed_loop_evaluator.py, counted
  per validator by ``ValidationCountingAggregator`` (validators.py).

Shapes follow ``modules/metrics/closed_loop.py``: boxes [..., 5] (x, y, yaw, length, width; ``boxes.py``), scenes
aligned on frames [B, T], ``mask`` True on the evaluated frames.
"""

from __future__ import annotations

from enum import IntEnum

import torch
from torch import Tensor

from core.scene import Category
from modules.metrics.boxes import box_corners, boxes_intersect
from modules.metrics.closed_loop import _SceneRate


class CollisionType(IntEnum):
    """l5kit's ``CollisionType`` values (evaluation/metrics.py), and NONE for a frame without collision."""

    NONE = -1
    FRONT = 0
    REAR = 1
    SIDE = 2


# The notebook's intervention validators in its order: at equal first failing frames the earlier one takes the scene
# (``process_interventions`` replaces the minimum only on a strictly smaller frame).
VALIDATORS = ("displacement_error_l2", "distance_ref_trajectory", "collision_front", "collision_rear",
              "collision_side")
DISPLACEMENT_M = 30.0  # RangeValidator("displacement_error_l2", max_value=30)
REFERENCE_M = 4.0  # RangeValidator("distance_ref_trajectory", max_value=4)
REFERENCE_FRACTION = 0.8  # DistanceToRefTrajectoryMetric's default scene_fraction
AGENT_RANGE_M = 50.0  # SimulationConfig.distance_th_close of the closed-loop notebooks
NOTEBOOK_HORIZON_FRAMES = 50  # the notebooks' num_simulation_steps: frames 0-49, 5 s at 10 Hz

# Our corners run front-left, rear-left, rear-right, front-right (boxes.py); l5kit's sides, in its order.
_SIDE_START = [0, 2, 0, 3]  # front FL-FR, rear RR-RL, left FL-RL, right FR-RR
_SIDE_END = [3, 1, 1, 2]


def side_overlaps(ego: Tensor, agent: Tensor) -> Tensor:
    """[..., 4] length of the ego's front, rear, left and right edge inside the agent's (closed) box: shapely's
    ``agent_bbox.intersection(side).length`` in ``detect_collision``. Each edge is clipped to the agent box in the
    agent's frame (Liang-Barsky), relative to the agent's centre so world coordinates lose no precision."""
    rel = torch.cat([ego[..., :2] - agent[..., :2], ego[..., 2:]], dim=-1)
    x, y = box_corners(rel).unbind(dim=-1)  # [..., 4] each
    c, s = torch.cos(agent[..., 2])[..., None], torch.sin(agent[..., 2])[..., None]
    local = torch.stack([c * x + s * y, c * y - s * x], dim=-1)  # [..., 4, 2]
    start, delta = local[..., _SIDE_START, :], local[..., _SIDE_END, :] - local[..., _SIDE_START, :]
    half = agent[..., None, 3:5] / 2
    inside = start.abs() <= half  # on an axis the edge runs parallel to, it is wholly in or wholly out
    step = torch.where(delta == 0, 1.0, delta)
    a, b = (-half - start) / step, (half - start) / step
    never, always = torch.where(inside, -torch.inf, torch.inf), torch.where(inside, torch.inf, -torch.inf)
    enter = torch.where(delta == 0, never, torch.minimum(a, b)).amax(-1).clamp_min(0.0)
    leave = torch.where(delta == 0, always, torch.maximum(a, b)).amin(-1).clamp_max(1.0)
    return (leave - enter).clamp_min(0.0) * delta.norm(dim=-1)


def collision_types(ego: Tensor, agents: Tensor, eligible: Tensor) -> Tensor:
    """int [B, T] ``CollisionType`` of each frame, as ``detect_collision`` gives it: among the agents within range
    (centres closer than half the sum of the boxes' diagonals, ``within_range``) whose box intersects the ego's
    (shapely's ``intersects``: touching counts), the first one (the lowest column, l5kit's first in the frame's
    array) decides; its type is the ego edge with the longest stretch inside it, the first on ties (``np.argmax``:
    front, rear, left, right), left and right both SIDE. ego [B, T, 5], agents [B, T, A, 5], eligible bool [B, T, A]."""
    none = torch.full(ego.shape[:-1], int(CollisionType.NONE), dtype=torch.long, device=ego.device)
    if agents.shape[-2] == 0:
        return none
    gap = (agents[..., :2] - ego[..., None, :2]).norm(dim=-1)
    reach = 0.5 * (ego[..., None, 3:5].norm(dim=-1) + agents[..., 3:5].norm(dim=-1))
    hit = eligible & (gap < reach)
    pairs = hit.nonzero(as_tuple=True)  # the overlap test, the costly part, on the few pairs in range only
    hit[pairs] = boxes_intersect(ego[pairs[:-1]], agents[pairs])
    first = hit.to(torch.uint8).argmax(dim=-1)
    agent = agents.gather(-2, first[..., None, None].expand(*first.shape, 1, 5)).squeeze(-2)
    kind = side_overlaps(ego, agent).argmax(dim=-1).clamp_max(int(CollisionType.SIDE))
    return torch.where(hit.any(dim=-1), kind, none)


def l5kit_agents(ego: Tensor, agents: Tensor, agents_valid: Tensor, category: Tensor, mask: Tensor,
                 range_m: float = AGENT_RANGE_M) -> Tensor:
    """bool [B, T, A]: the agents l5kit's closed loop collides with. At the first evaluated frame (l5kit's frame 0)
    ``_filter_agents`` keeps the vehicles whose centre is closer than ``range_m`` to the ego's; ``disable_agents``
    zeroes every other track in every frame, so a kept track counts wherever it is present later, and no track
    appearing later counts. category [B, T, A] ``Category`` (l5kit keeps PERCEPTION_LABEL_CAR > 0.5 only; our
    VEHICLE also holds vans, trucks and buses)."""
    rows = torch.arange(ego.shape[0], device=ego.device)
    start = mask.to(torch.uint8).argmax(dim=1)
    near = (agents[rows, start, :, :2] - ego[rows, start, None, :2]).norm(dim=-1) < range_m
    kept = agents_valid[rows, start] & (category[rows, start] == Category.VEHICLE) & near
    return agents_valid & kept[:, None]


def horizon_mask(mask: Tensor, horizon_frames: int | None) -> Tensor:
    """The first ``horizon_frames`` evaluated frames of each scene (None: all): l5kit's notebooks simulate
    ``NOTEBOOK_HORIZON_FRAMES``, so nothing after them exists for any validator."""
    return mask if horizon_frames is None else mask & (mask.cumsum(dim=1) <= horizon_frames)


def _first(flags: Tensor) -> Tensor:
    """int [B]: first True frame of flags [B, T], -1 if none."""
    first = flags.to(torch.uint8).argmax(dim=1)
    return torch.where(flags.any(dim=1), first, torch.full_like(first, -1))


def first_failures(sim_xy: Tensor, log_xy: Tensor, kinds: Tensor, mask: Tensor) -> Tensor:
    """int [B, 5]: each validator's first failing frame (``VALIDATORS`` order; -1: passes), ``RangeValidator`` with
    no allowed duration. Displacement: the simulated vs the logged position of the same frame is > 30 m. Reference:
    over the first int(0.8 N) of the N evaluated frames, the nearest logged position of the evaluated frames (l5kit's
    reference is the simulated stretch of the log) is > 4 m away. Collisions: the frame's ``kinds``. The first
    collision of a scene is the earliest of the last three columns, its type the column."""
    displacement = ((sim_xy - log_xy).norm(dim=-1) > DISPLACEMENT_M) & mask
    head = mask & (mask.cumsum(dim=1) <= torch.floor(REFERENCE_FRACTION * mask.sum(dim=1, keepdim=True)))
    nearest = torch.where(mask[:, None], (sim_xy[:, :, None] - log_xy[:, None]).norm(dim=-1), torch.inf).amin(-1)
    reference = head & (nearest > REFERENCE_M)
    collisions = [(kinds == kind) & mask for kind in (CollisionType.FRONT, CollisionType.REAR, CollisionType.SIDE)]
    return torch.stack([_first(f) for f in (displacement, reference, *collisions)], dim=1)


def failed_under(first: Tensor) -> Tensor:
    """int [B]: the ``VALIDATORS`` index a scene counts under (-1: none fails): the validator failing first, the
    earlier in ``VALIDATORS`` on a tie (``process_interventions`` keeps only that one's failure)."""
    frames = torch.where(first >= 0, first, torch.iinfo(first.dtype).max)
    under = frames.argmin(dim=1)
    return torch.where((first >= 0).any(dim=1), under, torch.full_like(under, -1))


def l5kit_failed_under(ego: Tensor, sim_xy: Tensor, log_xy: Tensor, agents: Tensor, agents_valid: Tensor,
                       category: Tensor, mask: Tensor, horizon_frames: int | None = None) -> Tensor:
    """int [B]: the validator each scene counts under in l5kit's evaluator (``failed_under``), on the first
    ``horizon_frames`` evaluated frames. ego [B, T, 5] boxes at the simulated poses, sim_xy / log_xy [B, T, 2]."""
    mask = horizon_mask(mask, horizon_frames)
    kinds = collision_types(ego, agents, l5kit_agents(ego, agents, agents_valid, category, mask))
    return failed_under(first_failures(sim_xy, log_xy, kinds, mask))


class L5KitFailureRate(_SceneRate):
    """% of scenes l5kit's evaluator counts under ``validator`` (one of ``VALIDATORS``), or under any (None). Input:
    ``l5kit_failed_under``'s [B], computed once for every validator's rate."""

    def __init__(self, validator: str | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.index = -1 if validator is None else VALIDATORS.index(validator)

    def per_scene(self, under: Tensor) -> Tensor:
        return under >= 0 if self.index < 0 else under == self.index

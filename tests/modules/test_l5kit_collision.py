"""l5kit's closed-loop collision accounting (modules/metrics/l5kit_collision.py) against hand-built boxes read off
l5kit's rule, and against a literal shapely transcription of ``detect_collision`` (l5kit/evaluation/metrics.py with
l5kit/planning/utils.py) on random frames."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import LineString, Polygon

from core.scene import Category
from modules.metrics.l5kit_collision import (
    VALIDATORS,
    CollisionType,
    L5KitFailureRate,
    collision_types,
    failed_under,
    first_failures,
    horizon_mask,
    l5kit_agents,
    l5kit_failed_under,
)
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.scoring import RolloutScorer
from pipelines.closed_loop.simulator import Rollout

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FRONT, REAR, SIDE, NONE = CollisionType.FRONT, CollisionType.REAR, CollisionType.SIDE, CollisionType.NONE
EGO = (0.0, 0.0, 0.0, 4.0, 2.0)  # x in [-2, 2], y in [-1, 1]


# --- l5kit's detect_collision, transcribed with shapely ----------------------------------------------------------

def l5kit_box(x, y, yaw, length, width) -> Polygon:
    """_get_bounding_box: corners front-left, front-right, rear-right, rear-left (extent[0] along the yaw)."""
    c, s, hl, hw = math.cos(yaw), math.sin(yaw), length / 2, width / 2
    return Polygon([(x + hl * c - hw * s, y + hl * s + hw * c), (x + hl * c + hw * s, y + hl * s - hw * c),
                    (x - hl * c + hw * s, y - hl * s - hw * c), (x - hl * c - hw * s, y - hl * s + hw * c)])


def l5kit_side_lengths(ego, agents) -> np.ndarray | None:
    """detect_collision up to its argmax: the first agent within range (within_range) whose box intersects the
    ego's; the length of each ego side (_get_sides: front, rear, left, right) inside it. None: no collision."""
    ego_box = l5kit_box(*ego)
    p = ego_box.exterior.coords[:-1]
    sides = [LineString([p[0], p[1]]), LineString([p[2], p[3]]), LineString([p[0], p[3]]), LineString([p[1], p[2]])]
    for agent in agents:
        distance = np.linalg.norm(np.array(ego[:2]) - np.array(agent[:2]))
        if not distance < 0.5 * (np.linalg.norm(ego[3:5]) + np.linalg.norm(agent[3:5])):
            continue
        box = l5kit_box(*agent)
        if ego_box.intersects(box):
            return np.asarray([box.intersection(side).length for side in sides])
    return None


def l5kit_detect(ego, agents) -> int:
    """The collision type: the longest side by np.argmax, left and right remapped onto SIDE."""
    lengths = l5kit_side_lengths(ego, agents)
    return int(NONE) if lengths is None else min(int(np.argmax(lengths)), int(SIDE))


def numerical_tie(ego, agents) -> bool:
    """Two sides of different types within 1e-9 m of the longest: rounding picks l5kit's answer. An agent across
    the ego's whole length cuts the parallel front and rear edges equally, so these ties are not rare."""
    lengths = l5kit_side_lengths(ego, agents)
    if lengths is None:
        return False
    by_type = np.array([lengths[0], lengths[1], lengths[2:].max()])
    return np.sort(by_type)[-2] > by_type.max() - 1e-9


def ours(ego, agents, eligible=None) -> int:
    """The module's answer for one frame."""
    a = torch.tensor(agents, dtype=torch.float64).reshape(1, 1, -1, 5)
    ok = torch.ones(a.shape[:-1], dtype=torch.bool) if eligible is None else torch.tensor(eligible).reshape(1, 1, -1)
    return int(collision_types(torch.tensor(ego, dtype=torch.float64).reshape(1, 1, 5), a, ok)[0, 0])


# --- the per-frame rule ----------------------------------------------------------------------------------------

FRAMES = {
    "front_bumper": ([(3.5, 0.0, 0.0, 4.0, 2.0)], FRONT),  # front edge inside: 2 m, left/right 0.5 m each
    "from_behind": ([(-3.5, 0.2, 0.0, 4.0, 1.8)], REAR),
    "t_bone_left": ([(0.5, 2.5, math.pi / 2, 4.0, 2.0)], SIDE),  # 2 m of the left edge inside
    "t_bone_right": ([(-0.5, -2.5, -math.pi / 2, 4.0, 2.0)], SIDE),
    "oncoming_front_left": ([(3.8, 0.9, math.pi, 4.6, 1.9)], FRONT),  # front 1.05 m inside, left 0.5 m
    "touching_bumpers": ([(4.0, 0.0, 0.0, 4.0, 2.0)], FRONT),  # shapely intersects touching boxes: a collision
    "just_apart": ([(4.01, 0.0, 0.0, 4.0, 2.0)], NONE),
    "touching_a_corner": ([(3.5, 1.5, 0.0, 3.0, 1.0)], FRONT),  # one point: four zero lengths, argmax 0
    "agent_inside_the_ego": ([(0.5, 0.0, 0.3, 1.0, 0.5)], FRONT),  # no edge inside it: argmax 0 again
    "same_box": ([EGO], SIDE),  # l5kit's own test: left and right (4 m) beat front and rear (2 m)
    "front_left_tie": ([(2.0, 1.0, 0.0, 2.0, 2.0)], FRONT),  # 1 m of front and of left: the first maximum
    "rear_left_tie": ([(-2.0, 1.0, 0.0, 2.0, 2.0)], REAR),
    "corner_to_corner_out_of_range": ([(4.0, 2.0, 0.0, 4.0, 2.0)], NONE),  # intersects, but distance == reach
    "first_agent_decides": ([(0.5, 2.5, math.pi / 2, 4.0, 2.0), (3.5, 0.0, 0.0, 4.0, 2.0)], SIDE),
    "missing_first_agent": ([(30.0, 0.0, 0.0, 4.0, 2.0), (3.5, 0.0, 0.0, 4.0, 2.0)], FRONT),
    "nobody_near": ([(10.0, 0.0, 0.0, 4.0, 2.0), (0.0, -8.0, 1.0, 4.0, 2.0)], NONE),
}


@pytest.mark.parametrize("name", FRAMES)
def test_hand_built_frames_give_l5kits_collision_type(name):
    agents, expected = FRAMES[name]
    assert l5kit_detect(EGO, agents) == expected  # the transcription reads the rule as the table does
    assert ours(EGO, agents) == expected


def test_the_first_eligible_agent_decides():
    """An agent the filter drops does not take the frame from the one behind it."""
    agents = [(0.5, 2.5, math.pi / 2, 4.0, 2.0), (3.5, 0.0, 0.0, 4.0, 2.0)]
    assert ours(EGO, agents, [True, True]) == SIDE
    assert ours(EGO, agents, [False, True]) == FRONT
    assert ours(EGO, agents, [False, False]) == NONE


def random_frames(rng: np.random.Generator, n: int, agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Ego [n, 5] (a car) and agents [n, agents, 5] (bicycles to buses) up to 7 m away, half at UTM scale."""
    def boxes(low, high, *shape):
        size = rng.uniform(low, high, size=(*shape, 2))
        return np.concatenate([rng.uniform(-7, 7, (*shape, 2)), rng.uniform(-np.pi, np.pi, (*shape, 1)), size], -1)
    ego, other = boxes([3.5, 1.6], [5.5, 2.3], n), boxes([0.8, 0.5], [12.0, 2.6], n, agents)
    offset = np.where(rng.random((n, 1)) < 0.5, np.array([[664_000.0, 3_997_000.0]]), 0.0)
    ego[:, :2] += offset
    other[..., :2] += ego[:, None, :2]
    return ego, other


def test_vectorised_rule_matches_shapely_transcription_on_random_frames():
    rng = np.random.default_rng(0)
    ego, agents = random_frames(rng, 400, 3)
    got = collision_types(torch.tensor(ego)[:, None], torch.tensor(agents)[:, None],
                          torch.ones(agents.shape[:2], dtype=torch.bool)[:, None])[:, 0].numpy()
    want = np.array([l5kit_detect(e, a) for e, a in zip(ego, agents, strict=True)])
    tie = np.array([numerical_tie(e, a) for e, a in zip(ego, agents, strict=True)])
    assert tie.sum() < 20
    assert {int(k) for k in want[~tie]} == {NONE, FRONT, REAR, SIDE}  # every outcome is exercised
    assert (got == want)[~tie].all(), np.flatnonzero((got != want) & ~tie)


# --- the agent filter -------------------------------------------------------------------------------------------

def agent_scene(start: int = 0):
    """An ego parked at the origin for 6 frames and six agents, each overlapping its front bumper at frame 4."""
    T, hit = 6, (3.5, 0.0, 0.0, 4.0, 2.0)
    ego = torch.tensor(EGO, dtype=torch.float64).expand(1, T, 5)
    agents = torch.zeros(1, T, 6, 5, dtype=torch.float64)
    valid = torch.ones(1, T, 6, dtype=torch.bool)
    category = torch.full((1, T, 6), int(Category.VEHICLE), dtype=torch.int8)
    agents[0, :, :] = torch.tensor([10.0, 0.0, 0.0, 4.0, 2.0], dtype=torch.float64)
    agents[0, :, 1, 0] = 60.0  # 60 m away at the start
    agents[0, :, 2, 0] = 49.0  # 49 m away at the start
    category[0, :, 3] = int(Category.PEDESTRIAN)
    valid[0, :start + 2, 4] = False  # appears after the first evaluated frame
    valid[0, :start, 5] = False  # appears at the first evaluated frame
    agents[0, 4] = torch.tensor(hit, dtype=torch.float64)
    mask = torch.zeros(1, T, dtype=torch.bool)
    mask[0, start:] = True
    return ego, agents, valid, category, mask


@pytest.mark.parametrize("start", [0, 1])
def test_only_vehicles_present_at_the_first_frame_within_50_m_take_part(start):
    ego, agents, valid, category, mask = agent_scene(start)
    kept = torch.tensor([True, False, True, False, False, True])
    assert l5kit_agents(ego, agents, valid, category, mask)[0].equal(valid[0] & kept)  # by track, in every frame
    for col, counts in enumerate(kept.tolist()):  # each agent alone: its collision counts only if it is kept
        only = torch.zeros_like(valid)
        only[..., col] = valid[..., col]
        kinds = collision_types(ego, agents, l5kit_agents(ego, agents, only, category, mask))
        assert kinds[0].tolist() == [NONE] * 4 + [FRONT if counts else NONE] + [NONE], col


# --- first-failure accounting -----------------------------------------------------------------------------------

def accounting_case(T: int = 20):
    """sim / log positions [1, T, 2] on a straight 1 m-per-frame log, no collision, every frame evaluated."""
    log = torch.stack([torch.arange(T, dtype=torch.float64), torch.zeros(T, dtype=torch.float64)], -1)[None]
    return log.clone(), log, torch.full((1, T), int(NONE)), torch.ones(1, T, dtype=torch.bool)


def test_a_scene_counts_once_under_the_validator_that_fails_first():
    sim, log, kinds, mask = accounting_case(60)
    assert first_failures(sim, log, kinds, mask).tolist() == [[-1] * 5]
    kinds[0, 45:] = int(REAR)
    kinds[0, 50] = int(FRONT)
    assert first_failures(sim, log, kinds, mask).tolist() == [[-1, -1, 50, 45, -1]]
    assert failed_under(first_failures(sim, log, kinds, mask)).tolist() == [VALIDATORS.index("collision_rear")]
    sim[0, 40:, 0] -= 31.0  # 31 m behind the log from frame 40, still on its path
    first = first_failures(sim, log, kinds, mask)
    assert first.tolist() == [[40, -1, 50, 45, -1]]
    assert failed_under(first).tolist() == [VALIDATORS.index("displacement_error_l2")]


def test_equal_first_frames_go_to_the_earlier_validator():
    first = torch.tensor([[4, -1, 4, -1, -1], [-1, 6, -1, -1, 6], [-1, -1, -1, -1, 2], [-1, -1, -1, -1, -1]])
    assert failed_under(first).tolist() == [0, 1, 4, -1]


def test_reference_distance_counts_over_the_first_80_percent_only():
    sim, log, kinds, mask = accounting_case()
    sim[0, 16:, 1] = 5.0  # 5 m aside on the last 4 of 20 frames: outside int(0.8 * 20) = 16
    assert first_failures(sim, log, kinds, mask)[0, 1] == -1
    sim[0, 15, 1] = 4.5  # the 16th frame: inside
    assert first_failures(sim, log, kinds, mask)[0, 1] == 15
    sim[0, 15, 1] = 4.0  # RangeValidator fails above max_value only
    assert first_failures(sim, log, kinds, mask)[0, 1] == -1


def test_the_horizon_cuts_every_validator():
    T = 80
    sim, log, kinds, mask = accounting_case(T)
    mask[0, :3] = False  # nuPlan's history: evaluation starts at frame 3
    kinds[0, 60] = int(SIDE)
    assert horizon_mask(mask, 50)[0].nonzero().flatten().tolist() == list(range(3, 53))
    assert horizon_mask(mask, None).equal(mask)
    assert failed_under(first_failures(sim, log, kinds, mask)).tolist() == [4]
    assert failed_under(first_failures(sim, log, kinds, horizon_mask(mask, 50))).tolist() == [-1]
    sim[0, 45, 1] = 5.0  # frame 45 is the 43rd of 50 evaluated: past int(0.8 * 50) = 40
    assert failed_under(first_failures(sim, log, kinds, horizon_mask(mask, 50))).tolist() == [-1]
    assert failed_under(first_failures(sim, log, kinds, mask)).tolist() == [1]  # 0.8 * 77 frames reach it


# --- the metrics and the scorer ---------------------------------------------------------------------------------

def two_scene_rollout() -> Rollout:
    """Scene 0: the ego stands still and a vehicle present from the start runs into its rear at frame 30.
    Scene 1: a pedestrian walks into it at frame 10 and a vehicle first seen at frame 5 hits its front at 20."""
    B, T = 2, 60
    time_s = np.tile(0.1 * np.arange(T), (B, 1))
    pose = np.zeros((B, T, 3))
    boxes, valid = np.zeros((B, T, 2, 5)), np.zeros((B, T, 2), bool)
    category = np.full((B, T, 2), -1, np.int8)
    boxes[0, :, 0] = [-20.0, 0.0, 0.0, 4.0, 1.8]
    boxes[0, 30:, 0, 0] = -4.0
    valid[0, :, 0], category[0, :, 0] = True, Category.VEHICLE
    boxes[1, :, 0] = [0.0, 10.0, 0.0, 0.5, 0.5]
    boxes[1, 10:, 0, 1] = 0.9
    valid[1, :, 0], category[1, :, 0] = True, Category.PEDESTRIAN
    boxes[1, :, 1] = [20.0, 0.0, np.pi, 4.0, 1.8]
    boxes[1, 20:, 1, 0] = 4.0
    valid[1, 5:, 1], category[1, 5:, 1] = True, Category.VEHICLE
    mask = np.ones((B, T), bool)
    return Rollout(["a", "b"], ["m", "m"], 0, time_s, pose, pose.copy(), mask, mask, mask, boxes, valid,
                   agent_category=category)


def test_scorer_reports_l5kits_accounting_beside_the_papers():
    rollout = two_scene_rollout()
    scorer = RolloutScorer(EgoFootprint(4.87, 1.85), 0.1, "lateral")
    per_scene = scorer.update(rollout)
    assert per_scene["collision"].tolist() == [1.0, 1.0]  # the paper's: any overlap with any agent
    assert per_scene["collision_l5kit_rear"].tolist() == [1.0, 0.0]
    assert per_scene["collision_l5kit_front"].tolist() == [0.0, 0.0]  # the vehicle appears after frame 0
    assert per_scene["collision_l5kit_side"].tolist() == [0.0, 0.0]  # a pedestrian
    assert per_scene["l5kit_failed"].tolist() == [1.0, 0.0]
    report = scorer.compute()
    assert report["collision_l5kit_rear_pct"] == 50.0 and report["l5kit_failed_pct"] == 50.0
    assert report["collision_l5kit_front_pct"] == 0.0 and report["collision_pct"] == 100.0
    short = RolloutScorer(EgoFootprint(4.87, 1.85), 0.1, "lateral", l5kit_horizon_frames=30).update(rollout)
    assert short["collision_l5kit_rear"].tolist() == [0.0, 0.0]  # frames 0-29 only


def test_failure_rates_count_scenes_under_each_validator():
    ego, agents, valid, category, mask = agent_scene()
    under = l5kit_failed_under(ego.expand(2, -1, -1), ego[..., :2].expand(2, -1, -1), ego[..., :2].expand(2, -1, -1),
                               agents.expand(2, -1, -1, -1), valid.expand(2, -1, -1),
                               category.expand(2, -1, -1), torch.stack([mask[0], mask[0] & (torch.arange(6) < 4)]))
    assert under.tolist() == [VALIDATORS.index("collision_front"), -1]
    rates = {v: L5KitFailureRate(v) for v in (*VALIDATORS, None)}
    for rate in rates.values():
        rate.update(under)
    assert {v: float(r.compute()) for v, r in rates.items()} == {
        "displacement_error_l2": 0.0, "distance_ref_trajectory": 0.0, "collision_front": 50.0,
        "collision_rear": 0.0, "collision_side": 0.0, None: 50.0}

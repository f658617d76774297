"""Closed-loop metrics and oriented boxes against hand-made scenes, shapely and numpy transcriptions."""

from __future__ import annotations

import datetime
import math
import socket
import warnings
from typing import NamedTuple

import numpy as np
import pytest
import shapely
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from shapely.geometry import LineString, Point, Polygon

from modules.metrics.boxes import box_corners, box_corners_np, boxes_intersect, footprint_boxes
from modules.metrics.closed_loop import (
    NUPLAN_COMFORT,
    CollisionRate,
    ComfortViolationRate,
    DiscomfortRate,
    DistanceToReferenceRate,
    DrivableAreaRate,
    L2Error,
    LateralDeviationRate,
    distance_to_polyline,
)
from modules.metrics.open_loop import NAMES, OpenLoopMetrics
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.scoring import RolloutScorer
from pipelines.closed_loop.simulator import Rollout
from pipelines.datasets.nuplan.drivable import DrivableArea

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def np_corners(box) -> np.ndarray:
    """[4, 2] corners of one box (x, y, yaw, length, width): centre +- half length forward +- half width left."""
    x, y, yaw, length, width = (float(v) for v in box)
    forward, left = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    centre = np.array([x, y])
    return np.array([centre + sf * length / 2 * forward + sl * width / 2 * left
                     for sf, sl in ((1, 1), (-1, 1), (-1, -1), (1, -1))])


def intersects(a, b) -> bool:
    """The code's answer for one pair of boxes."""
    return bool(boxes_intersect(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)))


def shapely_intersects(a, b) -> bool:
    return Polygon(np_corners(a)).intersects(Polygon(np_corners(b)))


# --- boxes ------------------------------------------------------------------------------------------------------

D45 = 0.5 + 0.5 / math.sqrt(2)  # centre offset along the diagonal at which a 45 deg unit square touches a corner
BOX_CASES = {
    "overlap": ((0, 0, 0, 4, 2), (3, 0, 0, 4, 2), True),
    "edge_touch": ((0, 0, 0, 4, 2), (4, 0, 0, 4, 2), True),
    "edge_touch_lateral": ((0, 0, 0, 4, 2), (1, 2, 0, 4, 2), True),
    "corner_touch": ((0, 0, 0, 4, 2), (4, 2, 0, 4, 2), True),
    "miss_1cm": ((0, 0, 0, 4, 2), (4.01, 0, 0, 4, 2), False),
    "corner_miss_1cm": ((0, 0, 0, 4, 2), (4.01, 2.01, 0, 4, 2), False),
    "utm_miss_1mm": ((660000.25, 3990000.5, 0, 4, 2), (660004.251, 3990000.5, 0, 4, 2), False),
    "utm_overlap_1mm": ((660000.25, 3990000.5, 0, 4, 2), (660004.249, 3990000.5, 0, 4, 2), True),
    # A 45 deg square near the other's corner: the axis-aligned hulls overlap, only its own axes separate.
    "rot45_corner_miss": ((0, 0, 0, 1, 1), (D45 + 0.01, D45 + 0.01, math.pi / 4, 1, 1), False),
    "rot45_corner_hit": ((0, 0, 0, 1, 1), (D45 - 0.01, D45 - 0.01, math.pi / 4, 1, 1), True),
    # A 45 deg square pointing its corner at the other's edge.
    "rot45_point_miss": ((0, 0, 0, 1, 1), (0.5 + math.sqrt(0.5) + 0.01, 0.3, math.pi / 4, 1, 1), False),
    "rot45_point_hit": ((0, 0, 0, 1, 1), (0.5 + math.sqrt(0.5) - 0.01, 0.3, math.pi / 4, 1, 1), True),
}


@pytest.mark.parametrize("name", list(BOX_CASES))
def test_boxes_intersect_hand_cases(name):
    """Hand-made pairs, both argument orders, agree with the expected answer and with shapely."""
    a, b, expected = BOX_CASES[name]
    assert shapely_intersects(a, b) == expected
    assert intersects(a, b) == expected
    assert intersects(b, a) == expected


def test_box_corners_and_footprint():
    """Corners counter-clockwise from front-left; the footprint centre sits centre_offset ahead of the pose."""
    rng = np.random.RandomState(3)
    boxes = np.column_stack([rng.uniform(-50, 50, 20), rng.uniform(-50, 50, 20), rng.uniform(-4, 4, 20),
                             rng.uniform(0.5, 6, 20), rng.uniform(0.5, 3, 20)])
    got = box_corners(torch.tensor(boxes)).numpy()
    np.testing.assert_allclose(got, np.stack([np_corners(b) for b in boxes]), atol=1e-12)
    pose = torch.tensor([[10.0, -3.0, 2.0]], dtype=torch.float64)
    fp = footprint_boxes(pose, 5.0, 2.0, 1.461)[0].numpy()
    np.testing.assert_allclose(fp, [10 + 1.461 * math.cos(2.0), -3 + 1.461 * math.sin(2.0), 2.0, 5.0, 2.0])


def test_box_corners_numpy_matches_torch():
    """The numpy twin (rasteriser, nuPlan metrics) gives the torch corners in the same order, for [N, 5], [..., 5]
    and scalar length / width; a yaw-0 box at the origin lists front-left, rear-left, rear-right, front-right."""
    rng = np.random.RandomState(4)
    boxes = np.column_stack([rng.uniform(-50, 50, 30), rng.uniform(-50, 50, 30), rng.uniform(-4, 4, 30),
                             rng.uniform(0.5, 6, 30), rng.uniform(0.5, 3, 30)]).reshape(5, 6, 5)
    want = box_corners(torch.tensor(boxes)).numpy()
    np.testing.assert_allclose(box_corners_np(*np.moveaxis(boxes, -1, 0)), want, atol=1e-12)
    flat = boxes.reshape(-1, 5)
    np.testing.assert_allclose(box_corners_np(flat[:, 0], flat[:, 1], flat[:, 2], 4.0, 2.0),
                               box_corners(torch.tensor(np.column_stack([flat[:, :3], np.full((30, 2), [4.0, 2.0])])))
                               .numpy(), atol=1e-12)
    np.testing.assert_array_equal(box_corners_np(0.0, 0.0, 0.0, 4.0, 2.0), [[2, 1], [-2, 1], [-2, -1], [2, -1]])


def test_boxes_intersect_random_pairs_vs_shapely():
    """~2000 random pairs, local and UTM-scale with small boxes, agree with shapely (numerical ties excluded)."""
    rng = np.random.RandomState(0)
    n = 2000
    utm = np.arange(n) % 2 == 1
    size = np.where(utm, 0.6, 5.0)[:, None] * rng.uniform(0.1, 1.0, (n, 4))  # la, wa, lb, wb
    origin = np.where(utm[:, None], [660000.0, 3.99e6], [0.0, 0.0]) + rng.uniform(-100, 100, (n, 2))
    reach = size.max(axis=1)[:, None]
    offset = reach * rng.uniform(-1.3, 1.3, (n, 2))
    yaw = rng.uniform(-math.pi, math.pi, (n, 2))
    a = np.column_stack([origin, yaw[:, 0], size[:, 0], size[:, 1]])
    b = np.column_stack([origin + offset, yaw[:, 1], size[:, 2], size[:, 3]])
    got = boxes_intersect(torch.tensor(a), torch.tensor(b)).numpy()
    want, tie = np.zeros(n, bool), np.zeros(n, bool)
    for i in range(n):
        pa, pb = Polygon(np_corners(a[i])), Polygon(np_corners(b[i]))
        want[i] = pa.intersects(pb)
        tie[i] = not want[i] and pa.distance(pb) < 1e-6
    keep = ~tie
    assert keep.sum() > 0.99 * n
    assert 0.25 * n < want[keep].sum() < 0.75 * n  # both answers are well represented
    assert want[keep & utm].sum() > 0.1 * n and (~want[keep & utm]).sum() > 0.1 * n
    mismatch = np.flatnonzero(keep & (got != want))
    assert mismatch.size == 0, f"{mismatch.size} mismatches, first {a[mismatch[0]]} {b[mismatch[0]]}"


# --- CollisionRate ----------------------------------------------------------------------------------------------

def _pass_through_scene(hit_frames: int = 1):
    """The ego (4 x 2) drives along x at 10 m per frame through a parked agent at x=50 (frame 5); a second,
    far agent never collides. ``hit_frames=2`` lengthens the parked agent so frames 5 and 6 collide."""
    t = 10
    pose = torch.zeros(1, t, 3, dtype=torch.float64)
    pose[0, :, 0] = 10.0 * torch.arange(t)
    agent_len = 1.0 if hit_frames == 1 else 11.0
    yaw = 0.3 if hit_frames == 1 else 0.0
    parked = torch.tensor([50.0 + (agent_len - 1) / 2, 0.0, yaw, agent_len, 1.0], dtype=torch.float64)
    far = torch.tensor([50.0, 30.0, 0.0, 4.0, 2.0], dtype=torch.float64)
    agents = torch.stack([parked, far]).expand(1, t, 2, 5).clone()
    return pose, agents, torch.ones(1, t, 2, dtype=torch.bool), torch.ones(1, t, dtype=torch.bool)


def test_collision_prefilter_changes_no_result():
    """CollisionRate tests only the pairs within reach (``near_enough``): on random scenes its first collisions equal
    the exhaustive test's, and boxes touching corner to corner along their diagonals (centres exactly the sum of the
    half diagonals apart: the edge of the reach) still collide."""
    g = torch.Generator().manual_seed(5)
    b, t, a = 16, 60, 6
    pose = torch.cumsum(torch.rand(b, t, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 0.3, 0.02]), 1)
    agents = torch.cat([pose[:, :, None, :2] + 40 * torch.randn(b, t, a, 2, generator=g, dtype=torch.float64),
                        6 * torch.rand(b, t, a, 1, generator=g, dtype=torch.float64),
                        1 + 4 * torch.rand(b, t, a, 2, generator=g, dtype=torch.float64)], dim=-1)
    valid, mask = torch.rand(b, t, a, generator=g) < 0.8, torch.ones(b, t, dtype=torch.bool)
    metric = CollisionRate(4.0, 2.0, 1.0)
    ego = footprint_boxes(pose, 4.0, 2.0, 1.0)
    hit = (boxes_intersect(ego[:, :, None], agents) & valid).any(-1)
    exhaustive = torch.where(hit.any(1), hit.to(torch.uint8).argmax(1), -1)
    assert torch.equal(metric.first_collision(pose, agents, valid, mask), exhaustive)
    assert 0 < int((exhaustive >= 0).sum()) < b  # both outcomes occur
    # corner to corner: ego 4 x 2 at the origin, an agent 2 x 1 whose rear-right corner is the ego's front-left one
    corner = torch.tensor([2.0, 1.0], dtype=torch.float64)
    agent = torch.tensor([[[[*(corner + torch.tensor([1.0, 0.5], dtype=torch.float64)), 0.0, 2.0, 1.0]]]])
    touching = metric.first_collision(torch.tensor([[[-1.0, 0.0, 0.0]]], dtype=torch.float64), agent,
                                      torch.ones(1, 1, 1, dtype=torch.bool), torch.ones(1, 1, dtype=torch.bool))
    assert touching.tolist() == [0]
    assert Polygon(np_corners([0.0, 0.0, 0.0, 4.0, 2.0])).intersects(Polygon(np_corners(agent[0, 0, 0].tolist())))


def test_collision_pass_through():
    pose, agents, valid, mask = _pass_through_scene()
    metric = CollisionRate(4.0, 2.0)
    assert metric.first_collision(pose, agents, valid, mask).tolist() == [5]
    metric.update(pose, agents, valid, mask)
    assert metric.compute().item() == 100.0


def test_compute_follows_every_update_without_warnings():
    """compute() after a second update reflects both batches (torchmetrics caches compute() until its own
    update bookkeeping runs), and no 'compute called before update' warning is raised."""
    pose, agents, valid, mask = _pass_through_scene()
    clear = valid.clone()
    clear[:] = False  # no agent: no collision
    both = lambda a, b: tuple(torch.cat([x, y]) for x, y in zip(a, b, strict=True))  # noqa: E731
    hit, miss = (pose, agents, valid, mask), (pose, agents, clear, mask)
    metric = CollisionRate(4.0, 2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        metric.update(*both(hit, miss))
        assert metric.compute().item() == 50.0
        assert metric.last_per_scene.tolist() == [True, False]
        assert metric.last_first_collision.tolist() == [5, -1]
        metric.update(*both(hit, hit))
        assert metric.compute().item() == 75.0
        l2 = L2Error()
        xy = torch.zeros(1, 4, 2, dtype=torch.float64)
        l2.update(xy, xy + 1.0, torch.ones(1, 4, dtype=torch.bool))
        assert l2.compute().item() == pytest.approx(math.sqrt(2))
        l2.update(xy, xy + 3.0, torch.ones(1, 4, dtype=torch.bool))
        assert l2.compute().item() == pytest.approx(2 * math.sqrt(2))
        assert l2.last_per_scene.tolist() == pytest.approx([3 * math.sqrt(2)])


def test_collision_ignores_invalid_agent_and_masked_frame():
    pose, agents, valid, mask = _pass_through_scene()
    invalid = valid.clone()
    invalid[0, 5, 0] = False
    masked = mask.clone()
    masked[0, 5] = False
    for v, m in ((invalid, mask), (valid, masked)):
        metric = CollisionRate(4.0, 2.0)
        assert metric.first_collision(pose, agents, v, m).tolist() == [-1]
        metric.update(pose, agents, v, m)
        assert metric.compute().item() == 0.0
    # Two colliding frames, the first masked out: the second is the first collision.
    pose, agents, valid, mask = _pass_through_scene(hit_frames=2)
    assert CollisionRate(4.0, 2.0).first_collision(pose, agents, valid, mask).tolist() == [5]
    mask[0, 5] = False
    assert CollisionRate(4.0, 2.0).first_collision(pose, agents, valid, mask).tolist() == [6]


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -2.5])
def test_collision_centre_offset(yaw):
    """nuPlan's rear-axle pose: the 5 m box spans [-1.039, 3.961] m along the heading with the 1.461 m offset,
    [-2.5, 2.5] without; an agent 3.3 m ahead hits only with it, one 2.2 m behind only without it."""
    fwd = torch.tensor([math.cos(yaw), math.sin(yaw)], dtype=torch.float64)
    pose = torch.tensor([[[100.0, 200.0, yaw]]], dtype=torch.float64)  # [1, 1, 3]
    mask = torch.ones(1, 1, dtype=torch.bool)
    valid = torch.ones(1, 1, 1, dtype=torch.bool)
    for along, hit_with, hit_without in ((3.3, True, False), (-2.2, False, True)):
        xy = pose[0, 0, :2] + along * fwd
        agents = torch.cat([xy, torch.tensor([yaw, 1.0, 1.0], dtype=torch.float64)]).reshape(1, 1, 1, 5)
        for offset, expected in ((1.461, hit_with), (0.0, hit_without)):
            metric = CollisionRate(5.0, 2.0, centre_offset=offset)
            metric.update(pose, agents, valid, mask)
            assert metric.compute().item() == (100.0 if expected else 0.0), (along, offset)


# --- LateralDeviationRate and distance_to_polyline --------------------------------------------------------------

def _straight_log(t: int = 20):
    log = torch.zeros(1, t, 2, dtype=torch.float64)
    log[0, :, 0] = torch.arange(t, dtype=torch.float64)
    return log, torch.ones(1, t, dtype=torch.bool)


def test_lateral_deviation_threshold_and_mask():
    log, log_valid = _straight_log()
    mask = torch.ones(1, 20, dtype=torch.bool)
    for lateral, expected in ((1.9, 0.0), (2.1, 100.0)):
        sim = log.clone()
        sim[0, :, 0] += 0.37  # between logged vertices: the distance is to the path, not to the points
        sim[0, 3:, 1] = lateral
        metric = LateralDeviationRate()
        metric.update(sim, log, log_valid, mask)
        assert metric.compute().item() == expected
    sim = log.clone()
    sim[0, 7, 1] = 5.0
    masked = mask.clone()
    masked[0, 7] = False
    assert not LateralDeviationRate().per_scene(sim, log, log_valid, masked).item()
    assert LateralDeviationRate().per_scene(sim, log, log_valid, mask).item()


def test_distance_to_polyline_vs_shapely():
    """Random points against random polylines with trailing padding (and one with a single valid vertex)."""
    rng = np.random.RandomState(5)
    b, f, t = 4, 12, 60
    poly = np.cumsum(rng.normal(0, 3, (b, f, 2)), axis=1)
    valid = np.ones((b, f), bool)
    valid[1, 8:] = False
    valid[2, 1:] = False
    poly[~valid] = 1e3 * rng.normal(size=(int((~valid).sum()), 2))  # garbage in the padding
    points = poly[:, :1] + rng.normal(0, 10, (b, t, 2))
    got = distance_to_polyline(torch.tensor(points), torch.tensor(poly), torch.tensor(valid)).numpy()
    for i in range(b):
        vertices = poly[i][valid[i]]
        geom = LineString(vertices) if len(vertices) > 1 else Point(vertices[0])
        want = [geom.distance(Point(p)) for p in points[i]]
        np.testing.assert_allclose(got[i], want, atol=1e-9)


# --- DistanceToReferenceRate ------------------------------------------------------------------------------------

def test_distance_to_reference_first_80_percent():
    """20 evaluated frames: frames 0..15 are checked, 16..19 not; 3.9 m is never flagged."""
    log, log_valid = _straight_log()
    mask = torch.ones(1, 20, dtype=torch.bool)

    def flagged(frames, offset, m=mask):
        sim = log.clone()
        sim[0, frames, 1] = offset
        return bool(DistanceToReferenceRate().per_scene(sim, log, log_valid, m).item())

    assert not flagged(slice(16, 20), 4.1)
    assert flagged(slice(15, 16), 4.1)
    assert flagged(slice(0, 1), 4.1)
    assert not flagged(slice(0, 20), 3.9)
    # Only frames 2..11 evaluated: the first 8 of them (2..9) are checked.
    part = torch.zeros(1, 20, dtype=torch.bool)
    part[0, 2:12] = True
    assert flagged(slice(9, 10), 4.1, part)
    assert not flagged(slice(10, 12), 4.1, part)
    assert not flagged(slice(0, 2), 4.1, part)
    # Distance to the nearest logged position, not to the path: 3 m aside, midway between vertices 10 m apart.
    sparse, sparse_valid = log[:, ::10].clone(), log_valid[:, ::10]
    sim = torch.tensor([[[5.0, 3.0], [10.0, 0.0]]], dtype=torch.float64)
    two = torch.ones(1, 2, dtype=torch.bool)
    metric = DistanceToReferenceRate()
    metric.update(sim, sparse, sparse_valid, two)
    assert metric.compute().item() == 100.0


# --- DrivableAreaRate -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("outside, expected", [(0.29, False), (0.31, True), (-0.5, False)])
def test_drivable_area_corner_threshold(outside, expected):
    """A yawed 4.5 x 2 footprint whose outermost corner lies ``outside`` m beyond x=100 of a 100 m square."""
    area = DrivableArea(shapely.box(0.0, 0.0, 100.0, 100.0))
    yaw, length, width = 0.4, 4.5, 2.0
    probe = np_corners((0.0, 0.0, yaw, length, width))
    cx = 100.0 + outside - probe[:, 0].max()
    frames = np.stack([np_corners((cx - 30.0, 50.0, yaw, length, width)), np_corners((cx, 50.0, yaw, length, width)),
                       np_corners((20.0, 20.0, -yaw, length, width))])  # [T=3, 4, 2]
    dist_out = area.outside_m(frames)
    assert dist_out.shape == (3, 4)
    np.testing.assert_allclose(dist_out, np.maximum(frames[..., 0] - 100.0, 0.0), atol=1e-9)
    assert (dist_out[[0, 2]] == 0).all()
    corner_out = torch.tensor(dist_out)[None]
    metric = DrivableAreaRate()
    metric.update(corner_out, torch.ones(1, 3, dtype=torch.bool))
    assert metric.compute().item() == (100.0 if expected else 0.0)
    masked = torch.tensor([[True, False, True]])
    assert not DrivableAreaRate().per_scene(corner_out, masked).item()


def test_a_rollout_driven_off_the_drivable_area_scores_off_road():
    """The scorer end to end on nuPlan's rear-axle footprint (5.176 x 2.297 m, centre 1.461 m ahead): three scenes
    drive east, yawed 0.3 rad, and end with their outermost corner 0.31 m past the area's edge at x = 100 (off
    road), 0.29 m past it (inside the 0.3 m margin) and 0.31 m past it only on a frame the mask drops; a fourth
    drives the first scene's poses on a map whose area reaches x = 101. The corners are placed by an
    independent transcription (np_corners of the centre 1.461 m ahead of the pose)."""
    length, width, offset, yaw, frames = 5.176, 2.297, 1.461, 0.3, 12
    reach = np_corners((offset * math.cos(yaw), offset * math.sin(yaw), yaw, length, width))[:, 0].max()
    final = {"off": 100.31 - reach, "margin": 100.29 - reach}
    pose = np.zeros((4, frames, 3))
    pose[..., 1], pose[..., 2] = 50.0, yaw
    for b, end in enumerate((final["off"], final["margin"], final["off"], final["off"])):
        pose[b, :, 0] = end - 2.0 * np.arange(frames)[::-1]  # 2 m per frame, the last frame at ``end``
    mask = np.ones((4, frames), bool)
    mask[2, -1] = False
    corners = np.stack([np_corners((x + offset * math.cos(h), y + offset * math.sin(h), h, length, width))
                        for x, y, h in pose.reshape(-1, 3)]).reshape(4, frames, 4, 2)
    np.testing.assert_allclose(corners[:, -1, :, 0].max(axis=-1), [100.31, 100.29, 100.31, 100.31], atol=1e-9)
    assert (corners[:, :-1, :, 0] < 100.0).all()  # only the last frame leaves the area
    areas = {"m": DrivableArea(shapely.box(0.0, 0.0, 100.0, 100.0)),
             "wide": DrivableArea(shapely.box(0.0, 0.0, 101.0, 100.0))}
    time_s = np.tile(0.1 * np.arange(frames), (4, 1))
    rollout = Rollout(["off", "margin", "masked", "wide"], ["m", "m", "m", "wide"], 0, time_s, pose, pose.copy(),
                      np.ones((4, frames), bool), mask, mask, np.zeros((4, frames, 1, 5)),
                      np.zeros((4, frames, 1), bool), agent_category=np.full((4, frames, 1), -1, np.int8))
    scorer = RolloutScorer(EgoFootprint(length, width, offset), 0.1, "drivable", drivable=areas)
    outside = scorer.corner_outside(rollout)
    np.testing.assert_allclose(outside[:, -1].max(axis=-1), [0.31, 0.29, 0.31, 0.0], atol=1e-9)
    per_scene = scorer.update(rollout)
    assert per_scene["offroad_drivable"].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert per_scene["offroad"].tolist() == [1.0, 0.0, 0.0, 0.0]
    report = scorer.compute()
    assert report["offroad_drivable_pct"] == 25.0 and report["offroad_pct"] == 25.0
    assert report["offroad_lateral_pct"] == 0.0  # the log is the simulated path: off road only by the map


# --- DiscomfortRate and L2Error ---------------------------------------------------------------------------------

def test_discomfort_constant_acceleration_and_frames():
    dt, t = 0.1, 20
    time = dt * torch.arange(t, dtype=torch.float64)
    mask = torch.ones(1, t, dtype=torch.bool)
    mask[0, 15:] = False
    mask[0, 7] = False
    counted = [1, 2, 3, 4, 5, 9, 10, 11, 12, 13]  # interior frames whose neighbours are evaluated
    for a, expected in ((2.9, 0.0), (3.1, 100.0)):
        xy = torch.stack([0.5 * a * time**2, torch.zeros_like(time)], dim=-1)[None]
        xy[0, 7] = 1e3  # garbage at the masked frames never counts
        xy[0, 17] = -1e3
        metric = DiscomfortRate(dt)
        value, valid = metric.per_step(xy, mask)
        assert torch.nonzero(valid[0]).flatten().tolist() == counted
        metric.update(xy, mask)
        assert metric.count.item() == len(counted)
        assert metric.compute().item() == pytest.approx(expected)
    # A jolt at evaluated frame 3 spoils frames 2, 3 and 4 of the 10 counted.
    xy = torch.stack([0.5 * 2.9 * time**2, torch.zeros_like(time)], dim=-1)[None]
    xy[0, 3, 1] += 0.05
    metric = DiscomfortRate(dt)
    metric.update(xy, mask)
    assert metric.compute().item() == pytest.approx(30.0)


def test_l2_error_mean_over_masked_frames():
    rng = np.random.RandomState(2)
    sim, log = rng.normal(0, 5, (3, 15, 2)), rng.normal(0, 5, (3, 15, 2))
    mask = rng.uniform(size=(3, 15)) < 0.6
    mask[:, 0] = True
    metric = L2Error()
    metric.update(torch.tensor(sim), torch.tensor(log), torch.tensor(mask))
    d = np.hypot(*(sim - log).transpose(2, 0, 1))
    assert metric.compute().item() == pytest.approx(d[mask].mean(), rel=1e-12)
    per_scene = L2Error().per_scene(torch.tensor(sim), torch.tensor(log), torch.tensor(mask)).numpy()
    np.testing.assert_allclose(per_scene, [d[i][mask[i]].mean() for i in range(3)], rtol=1e-12)


# --- ComfortViolationRate ---------------------------------------------------------------------------------------

COMFORT_CASES = [(0.0, 0.0, False), (-5.0, 0.0, True), (-3.0, 0.7, False), (2.0, 0.0, False), (2.0, 0.7, False),
                 (3.0, 0.0, True), (3.0, -2.0, True)]


def test_comfort_violation_constant_acceleration():
    """Straight drives with constant longitudinal acceleration against nuPlan's [-4.05, 2.40] m/s^2."""
    dt, t = 0.1, 31
    time = dt * torch.arange(t, dtype=torch.float64)
    poses = []
    for accel, yaw, _ in COMFORT_CASES:
        s = 20.0 * time + 0.5 * accel * time**2
        poses.append(torch.stack([660000.0 + s * math.cos(yaw), 3.99e6 + s * math.sin(yaw),
                                  torch.full_like(s, yaw)], dim=-1))
    pose = torch.stack(poses)
    mask = torch.ones(len(COMFORT_CASES), t, dtype=torch.bool)
    mask[:, 25:] = False
    metric = ComfortViolationRate(dt)
    assert metric.per_scene(pose, mask).tolist() == [c[2] for c in COMFORT_CASES]
    metric.update(pose, mask)
    expected = 100.0 * sum(c[2] for c in COMFORT_CASES) / len(COMFORT_CASES)
    assert metric.compute().item() == pytest.approx(expected)


# nuPlan's ego_is_comfortable thresholds as the devkit publishes them (metric config ego_is_comfortable_statistics).
PUBLISHED_COMFORT = {"min_lon_accel": -4.05, "max_lon_accel": 2.40, "max_abs_lat_accel": 4.89,
                     "max_abs_yaw_rate": 0.95, "max_abs_yaw_accel": 1.93, "max_abs_lon_jerk": 4.13,
                     "max_abs_mag_jerk": 8.37}
SIGNAL_BOUNDS = {  # the signal of ComfortViolationRate.signals -> (lowest, highest) allowed value
    "lon_accel": (PUBLISHED_COMFORT["min_lon_accel"], PUBLISHED_COMFORT["max_lon_accel"]),
    **{name: (-PUBLISHED_COMFORT[key], PUBLISHED_COMFORT[key]) for name, key in (
        ("lat_accel", "max_abs_lat_accel"), ("yaw_rate", "max_abs_yaw_rate"), ("yaw_accel", "max_abs_yaw_accel"),
        ("lon_jerk", "max_abs_lon_jerk"), ("jerk", "max_abs_mag_jerk"))},
}


def polynomial_drive(frames: int, dt: float, x=(0.0, 0.0, 0.0), y=(0.0, 0.0, 0.0), yaw=(0.0, 0.0, 0.0),
                     centre_s: float = 0.0) -> torch.Tensor:
    """Poses [T, 3] whose x, y and yaw are cubics v t + a t^2 / 2 + j t^3 / 6 in t - centre_s, placed at a UTM-scale
    origin. On these the 15-frame quadratic smoothing is exact: polyorder 2 fits a quadratic exactly (at the ends
    too), and in a symmetric window a cubic's second derivative as well."""
    t = dt * torch.arange(frames, dtype=torch.float64) - centre_s

    def cubic(c):
        return c[0] * t + c[1] * t**2 / 2 + c[2] * t**3 / 6

    return torch.stack([660000.0 + cubic(x), 3.99e6 + cubic(y), cubic(yaw)], dim=-1)


def circle_drive(frames: int, dt: float, speed: float, yaw_rate: float) -> torch.Tensor:
    """Poses [T, 3] of a steady turn: constant speed and yaw rate, heading along the path (lateral acceleration
    v r, jerk magnitude v r^2, no longitudinal acceleration or jerk, no yaw acceleration)."""
    heading = 0.4
    yaw = heading + yaw_rate * dt * torch.arange(frames, dtype=torch.float64)
    radius = speed / yaw_rate
    return torch.stack([660000.0 + radius * (torch.sin(yaw) - math.sin(heading)),
                        3.99e6 - radius * (torch.cos(yaw) - math.cos(heading)), yaw], dim=-1)


class ComfortCase(NamedTuple):
    dt: float
    pose: torch.Tensor  # [T, 3]
    signal: str | None  # the signal the case is about
    extreme: float | None  # its analytic extreme
    breaks: bool  # whether that extreme is outside the signal's bound
    rel: float  # how close the smoothed extreme is: exact on polynomials, within 1 % on turns (a sinusoid)


def poly(frames, dt, signal, extreme, breaks, **motion) -> ComfortCase:
    return ComfortCase(dt, polynomial_drive(frames, dt, **motion), signal, extreme, breaks, 1e-6)


def turn(speed, yaw_rate, signal, extreme, breaks) -> ComfortCase:
    return ComfortCase(0.1, circle_drive(41, 0.1, speed, yaw_rate), signal, extreme, breaks, 0.01)


# Each breaking case has a twin a little under the same bound; both keep every other bound in truth. 10 Hz frames
# (nuPlan's) except the jerks: a jerk the smoothing reproduces needs a constant-jerk stretch of 29 frames, which at
# 10 Hz (2.8 s) takes the acceleration past its own bounds, so those run at 50 Hz.
COMFORT_BOUND_CASES = {
    "gentle_straight": poly(41, 0.1, None, None, False, x=(10.0, 0.5, 0.0)),
    "gentle_turn": turn(8.0, 0.3, None, None, False),
    "lon_accel_high": poly(41, 0.1, "lon_accel", 2.6, True, x=(10.0, 2.6, 0.0)),
    "lon_accel_high_under": poly(41, 0.1, "lon_accel", 2.2, False, x=(10.0, 2.2, 0.0)),
    "lon_accel_low": poly(41, 0.1, "lon_accel", -4.3, True, x=(20.0, -4.3, 0.0)),
    "lon_accel_low_under": poly(41, 0.1, "lon_accel", -3.8, False, x=(20.0, -3.8, 0.0)),
    "lat_accel": turn(15.0, 0.35, "lat_accel", 15.0 * 0.35, True),  # yaw rate 0.35, jerk 1.8
    "lat_accel_under": turn(15.0, 0.3, "lat_accel", 15.0 * 0.3, False),
    "yaw_rate": turn(2.0, 1.05, "yaw_rate", 1.05, True),  # lateral 2.1, jerk 2.2
    "yaw_rate_under": turn(2.0, 0.85, "yaw_rate", 0.85, False),
    # Standing, turning on the spot with a constant yaw acceleration for 0.8 s: the yaw rate peaks at 0.88 rad/s.
    "yaw_accel": poly(9, 0.1, "yaw_accel", 2.2, True, yaw=(0.0, 2.2, 0.0), centre_s=0.4),
    "yaw_accel_under": poly(9, 0.1, "yaw_accel", 1.7, False, yaw=(0.0, 1.7, 0.0), centre_s=0.4),
    # Straight on at 10 m/s, the acceleration ramping from -2.2 to +0.2 m/s^2 in 0.56 s.
    "lon_jerk": poly(29, 0.02, "lon_jerk", 4.4, True, x=(10.0, -1.0, 4.4), centre_s=0.28),
    "lon_jerk_under": poly(29, 0.02, "lon_jerk", 3.8, False, x=(10.0, -1.0, 3.8), centre_s=0.28),
    # A lateral acceleration ramp (-2.5 to +2.5 m/s^2) at a constant heading: jerk across the heading only.
    "jerk": poly(29, 0.02, "jerk", 9.0, True, x=(10.0, 0.0, 0.0), y=(0.0, 0.0, 9.0), centre_s=0.28),
    "jerk_under": poly(29, 0.02, "jerk", 7.8, False, x=(10.0, 0.0, 0.0), y=(0.0, 0.0, 7.8), centre_s=0.28),
}


def test_comfort_bounds_are_nuplans():
    assert NUPLAN_COMFORT == {"lon_accel": (PUBLISHED_COMFORT["min_lon_accel"], PUBLISHED_COMFORT["max_lon_accel"]),
                              **{name: high for name, (_, high) in SIGNAL_BOUNDS.items() if name != "lon_accel"}}


@pytest.mark.parametrize("name", list(COMFORT_BOUND_CASES))
def test_each_comfort_bound_fires_alone(name):
    """Each of the six signals leaves its published bound on a drive made to break only that one and fires the
    scene; the twin just under the bound and the gentle drives do not. The smoothed signal equals its analytic
    extreme and every other signal stays inside its bound, so a bound that were not checked, or checked against
    the wrong value or signal, fails its case."""
    case = COMFORT_BOUND_CASES[name]
    metric = ComfortViolationRate(case.dt)
    signals = metric.signals(case.pose)
    assert set(signals) == set(SIGNAL_BOUNDS)
    outside = {key for key, value in signals.items()
               if ((value < SIGNAL_BOUNDS[key][0]) | (value > SIGNAL_BOUNDS[key][1])).any()}
    assert outside == ({case.signal} if case.breaks else set())
    if case.signal is not None:
        value = signals[case.signal]
        got = value.min() if case.extreme < 0 else value.max()
        assert got.item() == pytest.approx(case.extreme, rel=case.rel)
    # padded with garbage frames the mask drops: the evaluated frames alone decide
    padded = torch.cat([case.pose, torch.full((5, 3), 1e4, dtype=torch.float64)])[None]
    mask = torch.ones(1, padded.shape[1], dtype=torch.bool)
    mask[0, len(case.pose):] = False
    assert metric.per_scene(padded, mask).tolist() == [case.breaks]
    metric.update(padded, mask)
    assert metric.compute().item() == (100.0 if case.breaks else 0.0)


def test_a_steady_turn_inside_every_bound_is_comfortable():
    """5 m/s at 0.9 rad/s: lateral 4.5 m/s^2, jerk 4.05 m/s^3, no longitudinal acceleration or jerk, all inside
    nuPlan's bounds (which the devkit applies to the state's body-frame accelerations). Projecting the smoothed
    world acceleration on the heading read the end windows as +-2.6 m/s^2 longitudinal and fired the scene."""
    pose = circle_drive(41, 0.1, 5.0, 0.9)
    metric = ComfortViolationRate(0.1)
    signals = metric.signals(pose)
    assert signals["lon_accel"].abs().max() < 0.1 and signals["lon_jerk"].abs().max() < 0.1
    assert signals["lat_accel"].median().item() == pytest.approx(4.5, rel=0.01)
    # the 1.5 s smoothing window spans 1.35 rad of the acceleration's rotation: its derivative reads 4.5 % low
    assert signals["jerk"].median().item() == pytest.approx(4.05, rel=0.06)
    assert not metric.per_scene(pose[None], torch.ones(1, 41, dtype=torch.bool)).item()


# --- DDP --------------------------------------------------------------------------------------------------------

SPLIT = 3  # rank 0 takes scenes [0, 3), rank 1 [3, 8)


def _ddp_batch():
    """A fixed random batch of 8 scenes for every metric of the DDP test."""
    g = torch.Generator().manual_seed(11)
    b, t, a, k = 8, 12, 3, 4
    pose = torch.cumsum(torch.rand(b, t, 3, generator=g, dtype=torch.float64), dim=1)
    log = pose[..., :2] + 0.5 * torch.randn(b, t, 2, generator=g, dtype=torch.float64)
    mask = torch.rand(b, t, generator=g) < 0.8
    mask[:, :3] = True
    mask[-1, 3:] = False
    agents = torch.cat([pose[:, :, None, :2] + 4 * torch.randn(b, t, a, 2, generator=g, dtype=torch.float64),
                        torch.rand(b, t, a, 1, generator=g, dtype=torch.float64),
                        torch.full((b, t, a, 2), 1.5, dtype=torch.float64)], dim=-1)
    agents_valid = torch.rand(b, t, a, generator=g) < 0.7
    traj = pose[:, None, :, :2] + torch.randn(b, k, t, 2, generator=g, dtype=torch.float64)
    probs = torch.rand(b, k, generator=g, dtype=torch.float64)
    open_mask = mask.clone()
    open_mask[2] = False  # one sample without a valid step
    return {"collision": (pose, agents, agents_valid, mask), "l2": (pose[..., :2], log, mask),
            "discomfort": (log, mask), "open_loop": (traj, probs, log, open_mask)}


def _ddp_metrics():
    return {"collision": CollisionRate(4.0, 2.0), "l2": L2Error(), "discomfort": DiscomfortRate(0.7),
            "open_loop": OpenLoopMetrics()}


def _flatten(results) -> dict[str, float]:
    out = {}
    for name, value in results.items():
        if isinstance(value, dict):
            out.update({f"{name}/{key}": float(v) for key, v in value.items()})
        else:
            out[name] = float(value)
    return out


def _ddp_worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size,
                            timeout=datetime.timedelta(seconds=60))
    try:
        part = slice(0, SPLIT) if rank == 0 else slice(SPLIT, None)
        metrics, batch = _ddp_metrics(), _ddp_batch()
        for name, metric in metrics.items():
            metric.update(*(x[part] for x in batch[name]))
        torch.save(_flatten({name: m.compute() for name, m in metrics.items()}), f"{out_dir}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(120)
def test_ddp_reduction_matches_single_process(tmp_path):
    """Two gloo ranks with 3 and 5 scenes compute, on each rank, the single-process value over all 8. The ranks
    are forked: spawned ones re-import torch, scipy and torchmetrics (~10 s on two cores)."""
    metrics, batch = _ddp_metrics(), _ddp_batch()
    for name, metric in metrics.items():
        metric.update(*batch[name])
    single = _flatten({name: m.compute() for name, m in metrics.items()})
    assert 0 < single["collision"] < 100 and 0 < single["discomfort"] < 100
    assert set(single) >= {f"open_loop/{n}" for n in NAMES}
    mp.start_processes(_ddp_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True, start_method="fork")
    for rank in range(2):
        got = torch.load(tmp_path / f"rank{rank}.pt")
        assert got.keys() == single.keys()
        for key, value in single.items():
            assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-12), (rank, key)

"""Static agents: cars parked along the curved roads, flickering low-confidence UNKNOWN detections, and the road works
a nuPlan log may pass (cones, barriers, a construction-zone sign: ``work_zone``, written by the nuPlan writer only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from pipelines.sample import road_network as rn
from pipelines.sample.geometry import Path


@dataclass(frozen=True)
class StaticAgents:
    position: np.ndarray  # (N, 2)
    yaw: np.ndarray  # (N,)
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray


def _forward_paths(loop: bool) -> list[Path]:
    out = []
    for d in rn.road_directions():
        if d.name.endswith("f"):
            out += [Path(ref) for gid, ref in zip(d.group_ids, d.references, strict=True)
                    if (gid in d.loop_groups) == loop]
    return out


def _place(paths: list[Path], lateral: float, rng: np.random.Generator, gap: tuple[float, float],
           length: tuple[float, float], fill: float) -> list[tuple[np.ndarray, float, float]]:
    """Boxes along paths at a lateral offset, with random gaps; ``fill`` = share of slots occupied."""
    out = []
    for path in paths:
        s = rng.uniform(0.5, 3.0)
        while True:
            size = rng.uniform(*length)
            if s + size > path.length - 0.5:
                break
            if rng.random() < fill:
                p, h = path.pose(np.array([s + size / 2]), lateral)
                out.append((p[0], float(h[0]), size))
            s += size + rng.uniform(*gap)
    return out


def parked_cars(rng: np.random.Generator) -> StaticAgents:
    lateral = -(rn.VERGE[0] + rn.VERGE[1]) / 2
    boxes = _place(_forward_paths(loop=True), lateral, rng, gap=(1.2, 4.0), length=(4.2, 5.0), fill=0.5)
    return _static(boxes, rng, width=(1.75, 1.95), height=(1.4, 1.7))


def unknown_objects(rng: np.random.Generator) -> StaticAgents:
    """Street furniture and clutter on the verges where nothing parks, as perception reports them."""
    lateral = (rn.VERGE[0] + rn.VERGE[1]) / 2
    paths = _forward_paths(loop=True) + _forward_paths(loop=False)
    boxes = _place(paths, lateral, rng, gap=(8.0, 30.0), length=(0.3, 0.8), fill=0.5)
    arms = _forward_paths(loop=False)
    boxes += _place(arms, -lateral, rng, gap=(8.0, 30.0), length=(0.3, 0.8), fill=0.5)
    return _static(boxes, rng, width=(0.3, 0.8), height=(0.5, 1.5))


def _static(boxes, rng, width, height) -> StaticAgents:
    n = len(boxes)
    return StaticAgents(
        position=np.array([b[0] for b in boxes]).reshape(n, 2),
        yaw=np.array([b[1] for b in boxes]),
        length=np.array([b[2] for b in boxes]),
        width=rng.uniform(*width, n),
        height=rng.uniform(*height, n),
    )


def flicker(rng: np.random.Generator, steps: int, count: int, on_rate: float = 0.02,
            off_rate: float = 0.01) -> np.ndarray:
    """Detection presence (steps, count) as a two-state Markov chain per object, as unstable detections do."""
    present = np.zeros((steps, count), bool)
    state = rng.random(count) < on_rate / (on_rate + off_rate)
    draws = rng.random((steps, count))
    for t in range(steps):
        state = np.where(state, draws[t] >= off_rate, draws[t] < on_rate)
        present[t] = state
    return present


# The road-works objects: nuPlan category -> (length, width, height) in metres (a 70 cm cone, a 2 m barrier panel,
# a construction-zone sign on its stand).
WORK_ZONE_SIZES: dict[str, tuple[float, float, float]] = {
    "traffic_cone": (0.4, 0.4, 0.7),
    "barrier": (2.0, 0.45, 1.0),
    "czone_sign": (0.6, 0.3, 1.8),
}
WORK_ZONE_CLEARANCE_M = 0.3  # kept free around every other static object
WORK_ZONE_START_M = 4.0  # not in the first metres of an arm group: the crosswalks' pedestrians pass there


@dataclass(frozen=True)
class WorkZone:
    """Static objects of one road-works site: their nuPlan category names and boxes (city frame)."""

    category: tuple[str, ...]
    position: np.ndarray  # (N, 2)
    yaw: np.ndarray  # (N,)
    extent: np.ndarray  # (N, 3) length, width, height


def box(position: np.ndarray, yaw: float, length: float, width: float) -> shapely.Polygon:
    """An oriented box (its centre, heading and size) as a polygon."""
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
    return shapely.Polygon(corners @ np.array([[c, s], [-s, c]]) + position)


def work_zone(rng: np.random.Generator, near: np.ndarray, avoid: list[shapely.Geometry]) -> WorkZone:
    """A sign, a row of cones and a barrier on the verge (the band between kerb and sidewalk that nothing moving
    enters) of the straight arm group nearest the points ``near`` (a log's ego path), on one side of the road
    chosen at random; an object that would come within ``WORK_ZONE_CLEARANCE_M`` of a polygon of ``avoid`` (the
    city's parked cars and street furniture) is left out."""
    paths = _forward_paths(loop=False)
    points = shapely.multipoints(near)
    path = paths[int(np.argmin([shapely.distance(shapely.LineString(p.points), points) for p in paths]))]
    lateral = float(rng.choice([-1.0, 1.0])) * (rn.VERGE[0] + rn.VERGE[1]) / 2
    layout = ["czone_sign"] + ["traffic_cone"] * int(rng.integers(3, 6)) + ["barrier"]
    s = rng.uniform(WORK_ZONE_START_M, max(WORK_ZONE_START_M, path.length - 16.0))
    blocked = shapely.union_all([shapely.buffer(g, WORK_ZONE_CLEARANCE_M) for g in avoid]) if avoid else None
    kept: list[tuple[str, np.ndarray, float]] = []
    for name in layout:
        length = WORK_ZONE_SIZES[name][0]
        if s + length > path.length - 0.5:
            break
        p, h = path.pose(np.array([s + length / 2]), lateral)
        if blocked is None or not blocked.intersects(box(p[0], float(h[0]), length, WORK_ZONE_SIZES[name][1])):
            kept.append((name, p[0], float(h[0])))
        s += length + rng.uniform(1.5, 3.0)
    return WorkZone(
        category=tuple(name for name, _, _ in kept),
        position=np.array([p for _, p, _ in kept]).reshape(-1, 2),
        yaw=np.array([h for _, _, h in kept]),
        extent=np.array([WORK_ZONE_SIZES[name] for name, _, _ in kept]).reshape(-1, 3),
    )

"""Static agents: cars parked along the curved roads, and flickering low-confidence UNKNOWN detections."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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

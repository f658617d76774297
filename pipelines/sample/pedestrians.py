"""Pedestrians: walkers circulating on the sidewalks, and crossers who use the crosswalks on WALK.

Sidewalks form three closed loops (the inside of each curved road, and one outer loop through the NW and
SE corners). Each loop has two walking lanes a metre apart, one per direction, so walkers only ever follow
each other. Every crosser owns one lane across its crosswalk and waits at a kerb corner between crossings,
in a spot no sidewalk lane passes through.
"""

from __future__ import annotations

import numpy as np

from pipelines.sample import geometry as g
from pipelines.sample import road_network as rn
from pipelines.sample.geometry import Path

WALK_LANES = (10.5, 11.5)  # lateral offsets (from the road centre) of the two walking lanes
WAIT_RADIUS = 6.2  # crossers wait this far from the kerb-corner centre (kerb arc radius 7)
CROSSER_LANES = ((10.4, 11.0), (11.8, 12.4))  # distance from the centre; first pair starts on the left side
MIN_GAP = 1.0
CROSSER_ACCEL = 0.8  # m/s^2: pedestrians start and stop smoothly


def _loop(pieces: list[np.ndarray]) -> np.ndarray:
    return np.vstack([p if k == 0 else p[1:] for k, p in enumerate(pieces)])


def sidewalk_loops(lateral: float) -> list[np.ndarray]:
    """The three closed sidewalk polylines at ``lateral`` metres from the road centre line."""
    dirs = {d.name: d for d in rn.road_directions()}
    r = rn.STOP_LINE - lateral
    c = rn.STOP_LINE

    def side(name: str, sign: float) -> np.ndarray:
        return _loop([g.offset(ref, sign * lateral) for ref in dirs[name].references])

    inner_1 = _loop([side("R1f", +1), g.arc((c, c), r, np.pi, 1.5 * np.pi, 0.5)])
    outer = _loop([side("R1f", -1), g.arc((-c, c), r, 0.0, -0.5 * np.pi, 0.5),
                   side("R2f", -1), g.arc((c, -c), r, np.pi, 0.5 * np.pi, 0.5)])
    return [inner_1, outer, -inner_1]


class Walkers:
    """Sidewalk pedestrians; each walking lane is a closed path walked in one direction."""

    def __init__(self, rng: np.random.Generator, spacing: float):
        self.paths: list[Path] = []
        lane_of, s, v0 = [], [], []
        for k, lateral in enumerate(WALK_LANES):
            for loop in sidewalk_loops(lateral):
                path = Path(loop if k == 0 else loop[::-1])
                self.paths.append(path)
                count = int(path.length // spacing)
                starts = np.sort(rng.uniform(0, path.length, count))
                starts = starts[np.concatenate([[True], np.diff(starts) > 2 * MIN_GAP + 1.0])]
                lane_of += [len(self.paths) - 1] * len(starts)
                s += list(starts)
                v0 += list(rng.uniform(1.0, 1.6, len(starts)))
        self.lane = np.array(lane_of)
        self.s = np.array(s)
        self.v0 = np.array(v0)
        self.v = self.v0 * 0.5
        n = len(self.s)
        self.length = rng.uniform(0.45, 0.7, n)
        self.width = rng.uniform(0.45, 0.65, n)
        self.height = rng.uniform(1.5, 1.9, n)

    def step(self, dt: float) -> None:
        gap = np.full(len(self.s), np.inf)
        for k, path in enumerate(self.paths):
            idx = np.flatnonzero(self.lane == k)
            if len(idx) < 2:
                continue
            order = idx[np.argsort(self.s[idx])]
            ahead = np.roll(order, -1)
            d = (self.s[ahead] - self.s[order]) % path.length
            gap[order] = d - (self.length[order] + self.length[ahead]) / 2
        target = np.minimum(self.v0, np.maximum(0.0, (gap - MIN_GAP) / 1.0))
        acc = np.clip((target - self.v) / 0.5, -2.0, 1.0)
        self.v = np.maximum(self.v + acc * dt, 0.0)
        self.s += self.v * dt
        for k, path in enumerate(self.paths):
            m = self.lane == k
            self.s[m] %= path.length

    def poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(self.s)
        pos, yaw = np.zeros((n, 2)), np.zeros(n)
        for k, path in enumerate(self.paths):
            m = self.lane == k
            pos[m], yaw[m] = path.pose(self.s[m])
        return pos, yaw, self.v[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)


class Crossers:
    """Pedestrians who cross a crosswalk during WALK and wait at the kerb corner otherwise."""

    def __init__(self, rng: np.random.Generator):
        starts, ends = [], []
        for side in rn.SIDES:
            rot = rn._rotation(side)
            for first_side, lanes in zip((+1, -1), CROSSER_LANES, strict=True):
                for x in lanes:
                    y = rn.STOP_LINE - np.sqrt(WAIT_RADIUS**2 - (rn.STOP_LINE - x) ** 2)
                    a, b = np.array([x, first_side * y]), np.array([x, -first_side * y])
                    starts.append(rot @ a)
                    ends.append(rot @ b)
        self.a, self.b = np.array(starts), np.array(ends)
        n = len(self.a)
        self.progress = np.zeros(n)  # 0 at the current kerb, 1 at the far one
        self.forward = np.ones(n, bool)  # walking a -> b (else b -> a)
        self.crossing = np.zeros(n, bool)
        self.v0 = rng.uniform(1.4, 1.7, n)
        self.v = np.zeros(n)
        self.length = rng.uniform(0.45, 0.6, n)
        self.width = rng.uniform(0.45, 0.55, n)
        self.height = rng.uniform(1.5, 1.9, n)
        self.span = np.linalg.norm(self.b - self.a, axis=1)

    def step(self, dt: float, walk_time_left: float) -> None:
        start = ~self.crossing & (self.span / self.v0 + 2 * self.v0 / CROSSER_ACCEL + 1.0 < walk_time_left)
        self.crossing |= start
        remaining = (1.0 - self.progress) * self.span
        target = np.minimum(self.v0, np.sqrt(2 * CROSSER_ACCEL * remaining))
        self.v = np.where(self.crossing, np.minimum(self.v + CROSSER_ACCEL * dt, target), 0.0)
        self.progress = np.where(self.crossing, self.progress + self.v * dt / self.span, self.progress)
        arrived = self.crossing & ((1.0 - self.progress) * self.span < 0.01)
        self.crossing &= ~arrived
        self.forward = np.where(arrived, ~self.forward, self.forward)
        self.progress = np.where(arrived, 0.0, np.minimum(self.progress, 1.0))

    @property
    def clear(self) -> bool:
        return not self.crossing.any()

    def poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        frm = np.where(self.forward[:, None], self.a, self.b)
        to = np.where(self.forward[:, None], self.b, self.a)
        pos = frm + self.progress[:, None] * (to - frm)
        d = to - frm
        yaw = np.arctan2(d[:, 1], d[:, 0])
        return pos, yaw, self.v[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)

"""Reactive agents (the nuPlan devkit's option): logged vehicles that follow their own logged path with an
Intelligent Driver Model speed, so they slow down and stop for whatever is ahead on that path, the simulated
ego included, instead of driving through it.

Each vehicle present at the simulation start that moves at least ``min_travel_m`` in the log becomes an agent
with its logged positions from the start on as its path; every frame it advances along the path by IDM and its
simulated pose replaces the logged one in the live scene arrays (so features, metrics and renders see it).
An agent never gets ahead of its logged progress: the log holds what the IDM does not model (traffic lights,
turns, yielding at the junction), so agents only react by falling behind the log when something blocks them,
and catch up again. It is present in the frames where the log has the track. Parked or short tracks keep
replaying the log.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.scene import Category, SceneArrays


@dataclass(frozen=True)
class IDMConfig:
    """IDM parameters (the devkit's IDM agent defaults) and how a leader is found."""

    accel_max: float = 1.0  # m/s^2
    decel_comfort: float = 2.0  # m/s^2
    headway_s: float = 1.5
    min_gap_m: float = 1.0
    exponent: float = 4.0
    lookahead_m: float = 60.0  # path ahead searched for a leader
    corridor_m: float = 0.5  # lateral margin beyond the half widths
    min_travel_m: float = 1.0  # tracks moving less replay the log


def idm_acceleration(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, dv: np.ndarray, cfg: IDMConfig) -> np.ndarray:
    """IDM: a_max [1 - (v / v0)^delta - (s* / s)^2], s* = s0 + v T + v dv / (2 sqrt(a_max b)); dv = v - v_lead."""
    brake = 2 * np.sqrt(cfg.accel_max * cfg.decel_comfort)
    desired = cfg.min_gap_m + np.maximum(0.0, v * cfg.headway_s + v * dv / brake)
    free = 1.0 - (v / np.maximum(v0, 0.1)) ** cfg.exponent
    return cfg.accel_max * (free - (desired / np.maximum(gap, 0.01)) ** 2)


class ReactiveAgents:
    """The reactive vehicles of one live scene (its arrays are overwritten as they move)."""

    def __init__(self, scene: SceneArrays, start: int, frame_s: float, cfg: IDMConfig = IDMConfig()) -> None:
        self.scene, self.start, self.frame_s, self.cfg = scene, start, frame_s, cfg
        self.tracks, self.paths, self.arc, self.logged_arc = [], [], [], []
        speeds, v0 = [], []
        for k in np.flatnonzero(scene.slot[start] >= 0):
            seen = scene.slot[start:, k] >= 0
            rows = scene.slot[start:, k][seen]
            if scene.agent_category[rows[0]] != Category.VEHICLE:
                continue
            path = scene.agent_xy[rows]
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
            if arc[-1] < cfg.min_travel_m:
                continue
            self.tracks.append(k)
            self.paths.append(path)
            self.arc.append(arc)
            # the logged arc length at every frame from the start (held where the track is missing)
            self.logged_arc.append(arc[np.maximum(np.cumsum(seen) - 1, 0)])
            logged = np.linalg.norm(scene.agent_velocity[rows], axis=1)
            speeds.append(logged[0])
            v0.append(max(float(logged.max()), 1.0))
        self.s = np.zeros(len(self.tracks))
        self.v = np.asarray(speeds, np.float64)
        self.v0 = np.asarray(v0, np.float64)
        self.size = np.array([scene.agent_extent[scene.slot[start, k]] for k in self.tracks]).reshape(-1, 2)

    def _pose(self, i: int, s: float) -> tuple[np.ndarray, float]:
        """Position and heading at arc length s along agent i's path (held at its end)."""
        arc, path = self.arc[i], self.paths[i]
        j = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(arc) - 2))
        seg = arc[j + 1] - arc[j]
        w = 0.0 if seg <= 0 else np.clip((s - arc[j]) / seg, 0.0, 1.0)
        d = path[j + 1] - path[j]
        return path[j] + w * d, float(np.arctan2(d[1], d[0]))

    def _leader(self, i: int, obstacles: np.ndarray, speeds: np.ndarray) -> tuple[float, float]:
        """(bumper gap, leader speed) to the nearest obstacle (x, y, length, width) on agent i's path ahead."""
        arc, path = self.arc[i], self.paths[i]
        ahead = (arc > self.s[i]) & (arc <= self.s[i] + self.cfg.lookahead_m)
        if not ahead.any() or len(obstacles) == 0:
            return np.inf, 0.0
        pts, along = path[ahead], arc[ahead] - self.s[i]
        dist = np.linalg.norm(obstacles[:, None, :2] - pts[None], axis=-1)  # (C, M)
        nearest = dist.argmin(axis=1)
        lateral = dist[np.arange(len(obstacles)), nearest]
        on_path = lateral <= (self.size[i, 1] + obstacles[:, 3]) / 2 + self.cfg.corridor_m
        if not on_path.any():
            return np.inf, 0.0
        gaps = along[nearest] - (self.size[i, 0] + obstacles[:, 2]) / 2
        gaps = np.where(on_path, gaps, np.inf)
        c = int(gaps.argmin())
        return float(gaps[c]), float(speeds[c])

    def step(self, t: int, ego: np.ndarray, ego_size: tuple[float, float], ego_speed: float) -> None:
        """Advance every agent from frame t to t + 1 given the ego's box centre pose at t, and write the poses
        into the scene's rows of frame t + 1."""
        if not self.tracks:
            return
        positions = np.array([self._pose(i, s)[0] for i, s in enumerate(self.s)])
        present = self.scene.slot[t]
        others = np.flatnonzero(present >= 0)
        rows = present[others[~np.isin(others, self.tracks)]]
        obstacles = np.concatenate([
            np.column_stack([positions, self.size]),
            np.column_stack([self.scene.agent_xy[rows], self.scene.agent_extent[rows]]),
            [[ego[0], ego[1], ego_size[0], ego_size[1]]]])
        speeds = np.concatenate([self.v, np.linalg.norm(self.scene.agent_velocity[rows], axis=1), [ego_speed]])
        accel = np.empty(len(self.tracks))
        for i in range(len(self.tracks)):
            mask = np.ones(len(obstacles), bool)
            mask[i] = False  # not its own box
            gap, lead_v = self._leader(i, obstacles[mask], speeds[mask])
            accel[i] = idm_acceleration(self.v[i], self.v0[i], gap, self.v[i] - lead_v, self.cfg)
        accel = np.maximum(accel, -self.v / self.frame_s)  # stop, never reverse
        previous = self.s
        cap = np.array([a[min(t + 1 - self.start, len(a) - 1)] for a in self.logged_arc])
        self.s = np.minimum(previous + self.v * self.frame_s + 0.5 * accel * self.frame_s**2, cap)
        capped = self.s >= cap
        self.v = np.where(capped, (self.s - previous) / self.frame_s, np.maximum(self.v + accel * self.frame_s, 0.0))
        if t + 1 >= self.scene.num_frames:
            return
        for i, k in enumerate(self.tracks):
            row = self.scene.slot[t + 1, k]
            if row >= 0:
                xy, yaw = self._pose(i, self.s[i])
                self.scene.agent_xy[row], self.scene.agent_yaw[row] = xy, yaw
                self.scene.agent_velocity[row] = self.v[i] * np.array([np.cos(yaw), np.sin(yaw)])

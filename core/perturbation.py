"""BC-perturb's ego-pose perturbation (ChauffeurNet, l5kit): move the current ego pose by a random offset and
refit the future with a kinematic model so that it drives from the perturbed pose back to the logged path.

Why a refit and not the logged future: behaviour cloning trained on logged poses only ever sees the ego on its
path, so in closed loop a small error leads to states it never saw (covariate shift). Perturbed samples show it
states off the path together with a future that recovers. That future must be one a car can drive (or the
model learns to teleport), hence a kinematic model rather than a geometric blend.

The model (what ``refit_future`` integrates and the tests transcribe): a unicycle with bounded curvature and
acceleration; state (x, y, yaw, v), controls per step of duration dt: acceleration a and curvature kappa held
for the step:

    v'   = max(v + a dt, 0)               (a as applied: (v' - v) / dt, within accel_range)
    ds   = (v + v') / 2 dt                 (arc length of the step)
    dyaw = kappa ds                        (|kappa| <= max_curvature)
    x'   = x + ds cos(yaw + dyaw / 2),  y' = y + ds sin(yaw + dyaw / 2),  yaw' = yaw + dyaw

The controls: pure pursuit on the logged path (kappa = 2 sin(alpha) / d towards the path point a look-ahead
distance ahead of the ego's projection onto it: alpha its bearing, d its distance), and a progress/speed tracker
(a = progress_gain (s_log - s) + speed_gain (v_log - v): s the arc length along the logged path, s_log and v_log
the logged ego's at the same time), so the refit also catches up with the logged ego in time, as l5kit's
Ackermann fit to the logged positions does. The logged path is extended straight beyond its ends, so that a
pose perturbed behind its start or a look-ahead past its end has a path to follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.geometry import wrap_to_pi


@dataclass(frozen=True)
class EgoPerturbation:
    """``model.inputs.ego_perturb``: prob (share of perturbed training samples; 0 = off) and the offsets' stds in
    the ego's body frame (l5kit's BC-perturb: 0.5 m lateral, 1.5 m longitudinal, pi / 6 yaw); the refit's
    controller and limits (ours: l5kit's fit is an optimisation, not a controller)."""

    prob: float = 0.0
    lateral_std: float = 0.5
    longitudinal_std: float = 1.5
    yaw_std: float = math.pi / 6
    lookahead_s: float = 1.0  # pure pursuit's look-ahead: this many seconds of travel ...
    min_lookahead_m: float = 4.0  # ... but at least this far
    max_curvature: float = 0.2  # 1/m: a 5 m turning radius
    accel_min: float = -4.0  # m/s^2
    accel_max: float = 3.0
    progress_gain: float = 2.0  # 1/s^2: the along-path gap to the logged ego ...
    speed_gain: float = 2.8  # 1/s: ... and the speed difference (critically damped with progress_gain 2)
    min_travel_m: float = 5.0  # a logged ego moving less over the horizon is not perturbed (it cannot drive back)
    # The frames this many seconds before the perturbed one bend towards it (``blend_past``; ChauffeurNet refits
    # the past too); 0: only the current pose moves (BC-perturb, whose model sees no ego history).
    past_blend_s: float = 0.0

    def draw(self, rng: np.random.Generator) -> np.ndarray | None:
        """(longitudinal, lateral, yaw) offsets, or None for an unperturbed sample (probability 1 - prob). Draws
        nothing when prob is 0, so the other draws of a sample stay those of an unperturbed run."""
        if self.prob <= 0.0 or rng.random() >= self.prob:
            return None
        return rng.normal(0.0, 1.0, 3) * np.array([self.longitudinal_std, self.lateral_std, self.yaw_std])


def offset_pose(pose: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The pose (x, y, yaw) moved by (longitudinal, lateral, yaw) in its own body frame."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    lon, lat, yaw = offset
    return np.array([pose[0] + c * lon - s * lat, pose[1] + s * lon + c * lat, pose[2] + yaw])


def blend_past(xy: np.ndarray, yaw: np.ndarray, times: np.ndarray, t: int, offset: np.ndarray,
               blend_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Copies of the ego's positions (F, 2) and yaws (F,) in which every frame f < t less than ``blend_s`` seconds
    before frame t (timestamps ``times``) is moved by the share w of the offset (``offset_pose``, in its own body
    frame), w = 3 s^2 - 2 s^3 with s = 1 - (times[t] - times[f]) / blend_s: from 0 (the logged pose, blend_s back)
    smoothly to 1 (the perturbed pose at t); older frames and frame t itself are unchanged (the caller moves t).
    ChauffeurNet's perturbation fits the trajectory through the perturbed pose from the logged start; this is our
    smooth stand-in for its past half."""
    xy, yaw = xy.copy(), yaw.copy()
    for f in np.flatnonzero(times[t] - times[:t] < blend_s):
        s = 1.0 - (times[t] - times[f]) / blend_s
        moved = offset_pose(np.array([xy[f, 0], xy[f, 1], yaw[f]]), (3 * s**2 - 2 * s**3) * offset)
        xy[f], yaw[f] = moved[:2], wrap_to_pi(moved[2])
    return xy, yaw


@dataclass
class KinematicRefit:
    """The refit future: poses (T, 3) at the target steps (world), and the states and controls that produced them:
    speeds (T + 1,) from the start, accelerations (T,) and curvatures (T,) per step."""

    poses: np.ndarray
    speeds: np.ndarray
    accelerations: np.ndarray
    curvatures: np.ndarray


class LoggedPath:
    """The logged ego positions (N, 2) as a polyline with arc lengths (0 at the first point), extended straight by
    ``extension_m`` before its first and after its last point (along its first and last segments)."""

    def __init__(self, xy: np.ndarray, start_yaw: float, extension_m: float = 200.0) -> None:
        xy = np.asarray(xy, np.float64)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        moving = np.flatnonzero(seg > 1e-6)  # a stopped ego repeats its position: zero-length segments
        first = np.array([math.cos(start_yaw), math.sin(start_yaw)])
        last = first if len(moving) == 0 else (xy[moving[-1] + 1] - xy[moving[-1]]) / seg[moving[-1]]
        self.points = np.vstack([xy[0] - extension_m * first, xy, xy[-1] + extension_m * last])
        self.arc = np.concatenate([[-extension_m, 0.0], np.cumsum(seg), [seg.sum() + extension_m]])
        self.logged_arc = self.arc[1:-1]  # the arc length of each logged point

    def project(self, p: np.ndarray) -> float:
        """Arc length of the nearest point of the polyline to p."""
        a, b = self.points[:-1], self.points[1:]
        ab = b - a
        w = np.clip(((p - a) * ab).sum(axis=1) / np.maximum((ab * ab).sum(axis=1), 1e-12), 0.0, 1.0)
        nearest = a + w[:, None] * ab
        i = int(np.argmin(((nearest - p) ** 2).sum(axis=1)))
        return float(self.arc[i] + w[i] * (self.arc[i + 1] - self.arc[i]))

    def point_at(self, s: float) -> np.ndarray:
        s = float(np.clip(s, self.arc[0], self.arc[-1]))
        return np.array([np.interp(s, self.arc, self.points[:, 0]), np.interp(s, self.arc, self.points[:, 1])])


def refit_future(start_pose: np.ndarray, start_speed: float, path: LoggedPath, target_index: np.ndarray,
                 dt: np.ndarray, p: EgoPerturbation) -> KinematicRefit:
    """Drive the kinematic model from ``start_pose`` (x, y, yaw) at ``start_speed`` for len(dt) steps, tracking the
    logged ego: at the end of step k it should be at logged point ``target_index[k]`` of ``path`` (the logged ego's
    position at that time; the start's logged point is index 0)."""
    s_log = np.concatenate([[0.0], path.logged_arc[target_index]])  # logged progress at the steps' starts and end
    v_log = np.diff(s_log) / dt  # the logged ego's mean speed over each step
    steps = len(dt)
    poses, speeds = np.zeros((steps, 3)), np.zeros(steps + 1)
    accelerations, curvatures = np.zeros(steps), np.zeros(steps)
    x, y, yaw = (float(v) for v in start_pose)
    v = speeds[0] = max(float(start_speed), 0.0)
    for k in range(steps):
        here = np.array([x, y])
        s = path.project(here)
        lookahead = max(p.min_lookahead_m, v * p.lookahead_s)
        to_goal = path.point_at(s + lookahead) - here
        distance = max(float(np.linalg.norm(to_goal)), 1e-6)
        alpha = math.atan2(to_goal[1], to_goal[0]) - yaw
        kappa = float(np.clip(2.0 * math.sin(alpha) / distance, -p.max_curvature, p.max_curvature))
        accel = p.progress_gain * (s_log[k] - s) + p.speed_gain * (v_log[k] - v)
        v_next = max(v + float(np.clip(accel, p.accel_min, p.accel_max)) * dt[k], 0.0)
        ds = 0.5 * (v + v_next) * dt[k]
        dyaw = kappa * ds
        x, y = x + ds * math.cos(yaw + 0.5 * dyaw), y + ds * math.sin(yaw + 0.5 * dyaw)
        yaw += dyaw
        accelerations[k], curvatures[k] = (v_next - v) / dt[k], kappa
        v = speeds[k + 1] = v_next
        poses[k] = x, y, yaw
    return KinematicRefit(poses, speeds, accelerations, curvatures)


def perturbed_future(xy: np.ndarray, yaw: np.ndarray, speed: float, t: int, future: np.ndarray, times: np.ndarray,
                     offset: np.ndarray, p: EgoPerturbation) -> tuple[np.ndarray, np.ndarray] | None:
    """(the perturbed current pose (3,), its refit future (T, 3)) of a logged ego (positions xy (F, 2), unwrapped
    yaws (F,), timestamps ``times`` (F,) s, ``speed`` along its heading at frame t) at frame t, whose targets are
    the frames ``future`` (T,) (clamped to the scene); None when the logged ego travels less than ``min_travel_m``
    over them. Yaws stay unwrapped (the start's is yaw[t] + the yaw offset)."""
    future = np.minimum(future, len(xy) - 1)
    path = LoggedPath(xy[t: 2 * future[-1] - t + 1], float(yaw[t]))  # as far again beyond, for the look-ahead
    index = future - t
    if path.logged_arc[index[-1]] < p.min_travel_m:
        return None
    steps = np.diff(np.concatenate([[times[t]], times[future]]))
    dt = np.where(steps > 1e-6, steps, np.median(steps[steps > 1e-6]) if (steps > 1e-6).any() else 0.2)
    start = offset_pose(np.array([xy[t, 0], xy[t, 1], yaw[t]]), offset)
    refit = refit_future(start, speed, path, index, dt, p)
    return start, refit.poses

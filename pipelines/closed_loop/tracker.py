"""nuPlan's two-stage ego controller (``simulation.ego_controller: lqr``), batched over the scenes of a batch.

The devkit's ``TwoStageController.update_state`` (nuplan/planning/simulation/controller/two_stage_controller.py)
does not place the ego on the plan: an LQR tracker turns the plan into an acceleration and a steering-rate
command (``LQRTracker.track_trajectory``, controller/tracker/lqr.py), and a kinematic bicycle model about the rear
axle propagates the ego with them (``KinematicBicycleModel.propagate_state``, controller/motion_model/
kinematic_bicycle.py), so the simulated motion carries a controller's lag, overshoot and steering limits. Written
from the devkit's source (motional/nuplan-devkit e9241677), not copied; every default below is the devkit's.

Poses: the bicycle's reference point is the rear axle. nuPlan's poses are the rear axle
(``rear_axle_offset`` 0); Lyft's are the box centre, and the rear axle is ``rear_axle_offset`` behind it
(docs/paper-notes.md, "Ego controller"). The poses and kinematics handed back are those of the pose point.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from core.geometry import wrap_to_pi
from pipelines.closed_loop.policy import Plan

# tracker_utils.py's INITIAL_CURVATURE_PENALTY: a tiny weight on the initial curvature, so that a plan at rest (whose
# heading changes say nothing about it) still has a unique fit.
INITIAL_CURVATURE_PENALTY = 1e-10


@dataclass(frozen=True)
class BicycleConfig:
    """The kinematic bicycle: the vehicle (nuPlan's Pacifica, ``get_pacifica_parameters`` in
    nuplan/common/actor_state/vehicle_parameters.py) and ``KinematicBicycleModel.__init__``'s defaults (its config,
    ego_controller/motion_model/kinematic_bicycle_model.yaml, sets only the vehicle)."""

    wheelbase: float = 3.089  # m, the Pacifica's wheel_base
    rear_axle_offset: float = 0.0  # m from the pose point back to the rear axle (0: the pose is the rear axle)
    max_steering_angle: float = np.pi / 3  # rad, |steering angle| limit
    accel_time_constant: float = 0.2  # s, first-order low-pass filter on the acceleration command
    steering_time_constant: float = 0.05  # s, the same on the steering angle


@dataclass(frozen=True)
class LQRConfig:
    """The LQR tracker: the devkit's ego_controller/tracker/lqr_tracker.yaml (nuplan/planning/script/config/
    simulation/), the lateral cost split into its three diagonal weights."""

    q_longitudinal: float = 10.0  # velocity error
    r_longitudinal: float = 1.0  # acceleration
    q_lateral_error: float = 1.0  # q_lateral[0]
    q_heading_error: float = 10.0  # q_lateral[1]
    q_steering_angle: float = 0.0  # q_lateral[2]
    r_lateral: float = 1.0  # steering rate
    discretization_s: float = 0.1  # s, the tracker's time step (and the reference's resampling)
    tracking_horizon: int = 10  # steps of discretization_s the one-step LQR looks ahead
    jerk_penalty: float = 1e-4  # velocity-profile fit: penalty on acceleration differences
    curvature_rate_penalty: float = 1e-2  # curvature-profile fit: penalty on the curvature rate
    stopping_gain: float = 0.5  # stopping_proportional_gain of the P controller near a stop
    stopping_velocity: float = 0.2  # m/s: below it (current and reference) the P controller replaces the LQR


@dataclass
class BicycleState:
    """The controlled egos [B] each: rear-axle pose, speed along the heading and what the bicycle carries from
    step to step (the filtered acceleration and steering angle, the yaw rate for the yaw acceleration)."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    steering: np.ndarray
    yaw_rate: np.ndarray
    yaw_accel: np.ndarray


class KinematicBicycle:
    """``KinematicBicycleModel`` of the devkit, on [B] arrays."""

    def __init__(self, cfg: BicycleConfig = BicycleConfig()) -> None:
        self.cfg = cfg

    def initial_state(self, pose: np.ndarray, kinematics: np.ndarray) -> BicycleState:
        """The state of egos at ``pose`` [B, 3] with world ``kinematics`` [B, 6] (Plan order) of the pose point.
        The steering angle starts at 0, as the devkit's initial ego state (nuplan_scenario_queries.py sets
        tire_steering_angle=0.0: the logs have none)."""
        d, yaw = self.cfg.rear_axle_offset, pose[:, 2]
        heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
        rate = kinematics[:, 4]
        speed = (kinematics[:, 0:2] * heading).sum(-1)  # a point d ahead of the rear axle: the same speed along h,
        accel = (kinematics[:, 2:4] * heading).sum(-1) + rate ** 2 * d  # and w^2 d less acceleration along it
        return BicycleState(pose[:, 0] - d * heading[:, 0], pose[:, 1] - d * heading[:, 1], yaw, speed, accel,
                            np.zeros(len(pose)), rate, kinematics[:, 5])

    def propagate(self, state: BicycleState, accel_cmd: np.ndarray, steering_rate_cmd: np.ndarray,
                  dt: float) -> BicycleState:
        """One step of ``dt`` s: the commands through the low-pass filters (``_update_commands``), then forward
        Euler with the speed and steering angle at the step's start, the steering angle clipped to its limit
        (``propagate_state``)."""
        c = self.cfg
        accel = state.accel + dt / (dt + c.accel_time_constant) * (accel_cmd - state.accel)
        ideal_steering = state.steering + dt * steering_rate_cmd
        steering = state.steering + dt / (dt + c.steering_time_constant) * (ideal_steering - state.steering)
        steering = np.clip(steering, -c.max_steering_angle, c.max_steering_angle)
        speed = state.speed + accel * dt
        yaw_rate = speed * np.tan(steering) / c.wheelbase
        return BicycleState(state.x + state.speed * np.cos(state.yaw) * dt,
                            state.y + state.speed * np.sin(state.yaw) * dt,
                            wrap_to_pi(state.yaw + state.speed * np.tan(state.steering) / c.wheelbase * dt),
                            speed, accel, steering, yaw_rate, (yaw_rate - state.yaw_rate) / dt)

    def pose_and_kinematics(self, state: BicycleState) -> tuple[np.ndarray, np.ndarray]:
        """Pose [B, 3] and world kinematics [B, 6] (Plan order) of the pose point, a rigid point ``d`` ahead of
        the rear axle: v = s h + w d n, a = (ds/dt) h + s w n + (dw/dt) d n - w^2 d h (h the heading, n its
        normal, w the yaw rate; the rear axle does not slip sideways)."""
        d, w = self.cfg.rear_axle_offset, state.yaw_rate
        h = np.stack([np.cos(state.yaw), np.sin(state.yaw)], -1)
        n = np.stack([-h[:, 1], h[:, 0]], -1)
        pose = np.column_stack([state.x + d * h[:, 0], state.y + d * h[:, 1], state.yaw])
        velocity = state.speed[:, None] * h + (w * d)[:, None] * n
        accel = (state.accel - w ** 2 * d)[:, None] * h + (state.speed * w + state.yaw_accel * d)[:, None] * n
        return pose, np.column_stack([velocity, accel, w, state.yaw_accel])


@lru_cache(maxsize=8)
def _integration_weights(m: int, dt: float) -> np.ndarray:
    """W [m, m]: row k maps (initial value, rates 0 .. m-2) to the value at step k times dt, the devkit's design
    matrix of both profile fits (``_fit_initial_velocity_and_acceleration_profile``,
    ``_fit_initial_curvature_and_curvature_rate_profile`` in controller/tracker/tracker_utils.py): column 0 is dt,
    column j >= 1 is dt^2 where rate j - 1 has acted by step k (j <= k)."""
    weights = np.tril(np.full((m, m), dt * dt))
    weights[:, 0] = dt
    return weights


@lru_cache(maxsize=8)
def _velocity_fit(m: int, dt: float, jerk_penalty: float) -> np.ndarray:
    """The matrix [m, m] that maps the displacements along each pose's heading [m] to (v_0, a_0 .. a_{m-2}):
    the devkit's regularised least squares with x and y rows. Its normal matrix A^T A is W^T W whatever the
    headings (cos^2 + sin^2 = 1) and A^T y is W^T (displacements projected on the headings), so one matrix
    serves every scene."""
    weights = _integration_weights(m, dt)
    jerk = np.zeros((max(m - 2, 0), m))  # differences of consecutive accelerations (columns 1 ..)
    jerk[np.arange(m - 2), np.arange(1, m - 1)], jerk[np.arange(m - 2), np.arange(2, m)] = -1.0, 1.0
    return np.linalg.solve(weights.T @ weights + jerk_penalty * jerk.T @ jerk, weights.T)


def _profile(initial: np.ndarray, rates: np.ndarray, dt: float) -> np.ndarray:
    """[B, m] values from initial values [B] and rates [B, m - 1] (``_generate_profile_from_initial_condition_and_
    derivatives``)."""
    return initial[:, None] + np.concatenate([np.zeros((len(initial), 1)), np.cumsum(rates * dt, axis=1)], axis=1)


def velocity_curvature_profiles(poses: np.ndarray, dt: float, jerk_penalty: float,
                                curvature_rate_penalty: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and curvature profiles [B, N - 1] of rear-axle poses [B, N, 3] sampled every ``dt`` s, by the
    devkit's two regularised least-squares fits (``get_velocity_curvature_profiles_with_derivatives_from_poses``):
    velocity and acceleration from the displacements, then curvature and curvature rate from the heading changes
    given that velocity."""
    steps = np.diff(poses, axis=1)
    heading = poses[:, :-1, 2]
    m = steps.shape[1]
    along = steps[..., 0] * np.cos(heading) + steps[..., 1] * np.sin(heading)
    fit = along @ _velocity_fit(m, dt, jerk_penalty).T
    velocity = _profile(fit[:, 0], fit[:, 1:], dt)
    weights = _integration_weights(m, dt)
    design = velocity[:, :, None] * weights  # A = diag(v) W
    penalty = curvature_rate_penalty * np.eye(m)
    penalty[0, 0] = INITIAL_CURVATURE_PENALTY
    normal = design.transpose(0, 2, 1) @ design + penalty
    fit = np.linalg.solve(normal, (design.transpose(0, 2, 1) @ wrap_to_pi(steps[..., 2])[..., None]))[..., 0]
    return velocity, _profile(fit[:, 0], fit[:, 1:], dt)


def _resample(times: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """``values`` [B, P, C] at ``times`` [P], linearly at ``at`` [Q] (held beyond the ends, as np.interp): [B, Q, C]."""
    k = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 2)
    w = np.clip((at - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)[None, :, None]
    return (1 - w) * values[:, k] + w * values[:, k + 1]


@dataclass
class FittedReference:
    """A reference as the tracker reads it (``LQRTracker.fit``): rear-axle poses [B, P, 3] at times [P], the
    resampling grid [G] and the velocity and curvature profiles [B, G - 1] fitted on it."""

    times: np.ndarray
    poses: np.ndarray
    grid: np.ndarray
    velocity: np.ndarray
    curvature: np.ndarray


class LQRTracker:
    """The devkit's ``LQRTracker`` and ``TwoStageController`` on [B] scenes: a longitudinal LQR on the speed and a
    lateral LQR on (lateral error, heading error, steering angle), each a one-step LQR over the tracking horizon;
    near a stop a P controller on the speed. ``step`` advances the egos by one frame."""

    def __init__(self, cfg: LQRConfig = LQRConfig(), bicycle: BicycleConfig = BicycleConfig(),
                 frame_s: float = 0.1) -> None:
        self.cfg, self.bicycle, self.frame_s = cfg, KinematicBicycle(bicycle), frame_s

    def step(self, state: BicycleState, plan: Plan, origin: np.ndarray,
             elapsed_s: float) -> tuple[BicycleState, np.ndarray, np.ndarray]:
        """The egos one frame after ``state``, tracking ``plan`` made ``elapsed_s`` s ago from the poses ``origin``
        [B, 3] (the egos' at the planning frame: a devkit planner's trajectory starts at the ego's state); returns
        the new state, its poses [B, 3] and kinematics [B, 6] (the pose point's)."""
        return self.step_along(state, self.fit_plan(plan, origin), elapsed_s)

    def step_along(self, state: BicycleState, reference: FittedReference,
                   elapsed_s: float) -> tuple[BicycleState, np.ndarray, np.ndarray]:
        """``step`` on a reference fitted once (``fit_plan``): what a caller tracking one plan over many frames
        needs, as PDM-Closed's simulation of its proposals."""
        accel, steering_rate = self.commands_along(state, reference, elapsed_s)
        nxt = self.bicycle.propagate(state, accel, steering_rate, self.frame_s)
        return (nxt, *self.bicycle.pose_and_kinematics(nxt))

    def fit_plan(self, plan: Plan, origin: np.ndarray) -> FittedReference:
        """The reference of ``plan`` from the poses ``origin`` [B, 3] (see ``step``), fitted."""
        return self.fit(*self._reference(plan, origin))

    def _reference(self, plan: Plan, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Times and rear-axle poses [B, ., 3] of the plan from its time 0, yaw unwrapped: ``origin`` first, unless
        the plan has its own pose at 0 (the devkit's LogFuturePlanner starts at the logged state, not the ego's)."""
        if plan.times[0] > 0:
            times = np.concatenate([[0.0], plan.times])
            poses = np.concatenate([origin[:, None], plan.poses], axis=1)
        else:
            times, poses = plan.times, plan.poses.astype(np.float64)
            origin = poses[:, 0].copy()
        poses[..., 2] = origin[:, None, 2] + np.unwrap(poses[..., 2] - origin[:, None, 2], axis=1)
        d = self.bicycle.cfg.rear_axle_offset
        poses[..., 0] -= d * np.cos(poses[..., 2])
        poses[..., 1] -= d * np.sin(poses[..., 2])
        return times, poses

    def commands(self, state: BicycleState, times: np.ndarray, reference: np.ndarray,
                 elapsed_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Acceleration and steering-rate commands [B] tracking rear-axle ``reference`` poses [B, P, 3] at
        ``times`` [P] (from the plan's start) at ``elapsed_s`` (``LQRTracker.track_trajectory``)."""
        return self.commands_along(state, self.fit(times, reference), elapsed_s)

    def fit(self, times: np.ndarray, reference: np.ndarray) -> FittedReference:
        """Rear-axle ``reference`` poses [B, P, 3] at ``times`` [P] with their velocity and curvature profiles.
        The devkit refits them at every frame; they depend on the reference alone, so a caller may fit once
        (tuplan_garage's ``BatchLQRTracker._compute_reference_velocity_and_curvature_profile``, batch_lqr.py, caches
        them per proposal set)."""
        c = self.cfg
        dt = c.discretization_s
        # get_interpolated_reference_trajectory_poses: the reference resampled every dt from its start to its end
        grid = dt * np.arange(int(np.floor(times[-1] / dt + 1e-9)) + 1)
        poses = _resample(times, reference, grid)
        velocity, curvature = velocity_curvature_profiles(poses, dt, c.jerk_penalty, c.curvature_rate_penalty)
        return FittedReference(times, reference, grid, velocity, curvature)

    def commands_along(self, state: BicycleState, fitted: FittedReference,
                       elapsed_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``commands`` on a fitted reference."""
        c = self.cfg
        dt, horizon = c.discretization_s, c.tracking_horizon
        times, reference, grid = fitted.times, fitted.poses, fitted.grid
        # _compute_reference_velocity_and_curvature_profile: the speed one horizon ahead, curvatures over it
        reference_velocity = _resample(grid[:-1], fitted.velocity[..., None],
                                       np.array([elapsed_s + horizon * dt]))[:, 0, 0]
        curvature = _resample(grid[:-1], fitted.curvature[..., None], elapsed_s + dt * np.arange(horizon))[..., 0]
        # _compute_initial_velocity_and_lateral_state: errors to the reference's pose now
        now = _resample(times, reference, np.array([elapsed_s]))[:, 0]
        dx, dy = state.x - now[:, 0], state.y - now[:, 1]
        lateral = np.column_stack([-dx * np.sin(now[:, 2]) + dy * np.cos(now[:, 2]),
                                   wrap_to_pi(state.yaw - now[:, 2]), state.steering])
        v0 = state.speed
        # _longitudinal_lqr_controller: v_N = v_0 + N dt a, a held over the horizon
        gain = horizon * dt
        accel = -gain * c.q_longitudinal * (v0 - reference_velocity) / (gain ** 2 * c.q_longitudinal + c.r_longitudinal)
        steering_rate = self._lateral(lateral, v0[:, None] + dt * np.arange(horizon) * accel[:, None], curvature)
        # _stopping_controller: a P controller on the speed and no steering when both speeds are near 0
        stop = (reference_velocity <= c.stopping_velocity) & (v0 <= c.stopping_velocity)
        accel = np.where(stop, -c.stopping_gain * (v0 - reference_velocity), accel)
        return accel, np.where(stop, 0.0, steering_rate)

    def _lateral(self, initial: np.ndarray, velocity: np.ndarray, curvature: np.ndarray) -> np.ndarray:
        """Steering-rate commands [B] (``_lateral_lqr_controller``): the lateral state [B, 3] after the horizon is
        A x_0 + B u + g, composed from the Euler-discretised linearised dynamics along the velocity and curvature
        profiles [B, N] (e' = v psi, psi' = v (delta / L - kappa), delta' = u); the one-step LQR minimises the
        weighted final error plus r u^2, the heading and steering errors wrapped (``_solve_one_step_lqr``)."""
        c, dt, wheelbase = self.cfg, self.cfg.discretization_s, self.bicycle.cfg.wheelbase
        n = len(initial)
        a = np.tile(np.eye(3), (n, 1, 1))
        b, g = np.zeros((n, 3)), np.zeros((n, 3))
        for v, kappa in zip(velocity.T, curvature.T, strict=True):
            step = np.tile(np.eye(3), (n, 1, 1))
            step[:, 0, 1], step[:, 1, 2] = v * dt, v * dt / wheelbase
            a, b, g = step @ a, np.einsum("bij,bj->bi", step, b), np.einsum("bij,bj->bi", step, g)
            b[:, 2] += dt
            g[:, 1] -= v * kappa * dt
        error = np.einsum("bij,bj->bi", a, initial) + g
        error[:, 1:] = wrap_to_pi(error[:, 1:])
        q = np.array([c.q_lateral_error, c.q_heading_error, c.q_steering_angle])
        return -(b * q * error).sum(-1) / ((b * q * b).sum(-1) + c.r_lateral)

"""nuPlan's two-stage ego controller (pipelines/closed_loop/tracker.py) against the devkit's rules: the bicycle's
Euler steps in closed form, its circle and steering limit; the LQR tracker on a straight line, from a lateral
offset and near a stop; log replay through the controller stays near the log, the perfect controller is
unchanged."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.contract import InputSpec
from core.errors import InputError
from pipelines.closed_loop.policies import ConstantVelocityPolicy, LogReplayPolicy
from pipelines.closed_loop.policy import Plan
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.simulator import KINEMATICS, SimulationConfig, Simulator, _interpolate
from pipelines.closed_loop.tracker import BicycleConfig, BicycleState, KinematicBicycle, LQRTracker

DT = 0.1
WHEELBASE = 3.089  # the Pacifica's (get_pacifica_parameters)


def state(speed, yaw=0.0, y=0.0, accel=0.0, steering=0.0) -> BicycleState:
    """Egos [B] at x = 0 on the rear axle, at rest in everything not given."""
    speed = np.atleast_1d(np.asarray(speed, np.float64))
    full = [np.broadcast_to(np.asarray(v, np.float64), speed.shape).copy() for v in (yaw, y, accel, steering)]
    zeros = np.zeros_like(speed)
    return BicycleState(zeros.copy(), full[1], full[0], speed, full[2], full[3], zeros.copy(), zeros.copy())


def drive(bicycle: KinematicBicycle, s: BicycleState, accel, rate, steps: int) -> list[BicycleState]:
    out = [s]
    for _ in range(steps):
        out.append(bicycle.propagate(out[-1], np.asarray(accel, np.float64), np.asarray(rate, np.float64), DT))
    return out


def test_the_bicycle_on_constant_acceleration_follows_the_devkits_euler_steps():
    """Position moves with the speed at a step's start, speed with the filtered acceleration: held at a (the
    filter at rest), s_k = v0 k dt + a dt^2 k (k - 1) / 2; from 0, a_k = a (1 - r^k) with r = tau / (dt + tau)."""
    bicycle, k = KinematicBicycle(), np.arange(31)
    yaw, v0, a = 0.3, 5.0, 2.0
    held = drive(bicycle, state(v0, yaw, accel=a), a, 0.0, 30)
    along = np.array([s.x[0] * np.cos(yaw) + s.y[0] * np.sin(yaw) for s in held])
    np.testing.assert_allclose(along, v0 * k * DT + a * DT ** 2 * k * (k - 1) / 2, atol=1e-9)
    np.testing.assert_allclose([s.y[0] * np.cos(yaw) - s.x[0] * np.sin(yaw) for s in held], 0.0, atol=1e-12)
    np.testing.assert_allclose([s.speed[0] for s in held], v0 + a * k * DT, atol=1e-12)
    r = 0.2 / (DT + 0.2)  # accel_time_constant 0.2 s
    filtered = drive(bicycle, state(v0, yaw), a, 0.0, 30)
    np.testing.assert_allclose([s.accel[0] for s in filtered], a * (1 - r ** k), atol=1e-12)
    # v_k = v0 + dt sum_{j=1..k} a (1 - r^j)
    np.testing.assert_allclose([s.speed[0] for s in filtered], v0 + a * DT * (k - r * (1 - r ** k) / (1 - r)),
                               atol=1e-12)


def test_a_constant_steering_angle_drives_a_circle_of_radius_wheelbase_over_tan():
    """Forward Euler at a constant yaw rate w = v tan(delta) / L puts the poses on a regular polygon of side v dt
    and turn w dt, inscribed in a circle of radius v dt / (2 sin(w dt / 2)) -> L / tan(delta) as dt -> 0."""
    v, delta = 5.0, 0.2
    out = drive(KinematicBicycle(), state(v, steering=delta), 0.0, 0.0, 200)
    xy = np.array([[s.x[0], s.y[0]] for s in out])
    turn = v * np.tan(delta) / WHEELBASE * DT
    radius = v * DT / (2 * np.sin(turn / 2))
    # the polygon's centre: left of the first chord's midpoint, at radius cos(turn / 2) from it
    centre = np.array([v * DT / 2, radius * np.cos(turn / 2)])
    np.testing.assert_allclose(np.linalg.norm(xy - centre, axis=1), radius, rtol=1e-9)
    assert radius == pytest.approx(WHEELBASE / np.tan(delta), rel=1e-4)
    assert [s.steering[0] for s in out] == pytest.approx([delta] * len(out), abs=1e-15)
    assert out[-1].yaw_rate[0] == pytest.approx(v * np.tan(delta) / WHEELBASE)


def test_the_steering_angle_is_clipped_to_its_limit():
    """A 10 rad/s steering-rate command: the first step moves the angle dt / (dt + 0.05 s) of the way to
    dt * rate (the low-pass filter) and turns nothing yet (the yaw integrates the angle at the step's start);
    the angle then stops at pi / 3."""
    limit = np.pi / 3  # KinematicBicycleModel's max_steering_angle
    out = drive(KinematicBicycle(), state([4.0, 4.0]), 0.0, [10.0, -10.0], 20)
    steering = np.array([s.steering for s in out])
    np.testing.assert_allclose(steering[1], np.array([1.0, -1.0]) * DT / (DT + 0.05) * DT * 10.0, rtol=1e-12)
    np.testing.assert_array_equal(out[1].yaw, 0.0)
    assert np.abs(steering).max() == limit
    np.testing.assert_array_equal(steering[-1], [limit, -limit])
    assert out[-1].yaw_rate == pytest.approx([4.0 * np.tan(limit) / WHEELBASE, -4.0 * np.tan(limit) / WHEELBASE])
    tight = drive(KinematicBicycle(BicycleConfig(max_steering_angle=0.3)), state(4.0), 0.0, 10.0, 20)
    assert tight[-1].steering[0] == 0.3


def test_a_pose_point_ahead_of_the_rear_axle_moves_with_it_rigidly():
    """Lyft's poses are the box centre, d ahead of the rear axle: its velocity is v h + w d n (w x r, the rear
    axle not slipping sideways), its acceleration adds w' d n - w^2 d h; the state read back from it is the
    rear axle's (all but the steering angle, which starts straight)."""
    d = 1.425
    bicycle = KinematicBicycle(BicycleConfig(wheelbase=2.85, rear_axle_offset=d))
    for s in drive(bicycle, state(5.0, yaw=1.0, steering=0.2, accel=1.0), 1.0, 0.5, 30)[1:]:
        pose, kinematics = bicycle.pose_and_kinematics(s)
        h, n = np.array([np.cos(s.yaw[0]), np.sin(s.yaw[0])]), np.array([-np.sin(s.yaw[0]), np.cos(s.yaw[0])])
        np.testing.assert_allclose(pose[0], [s.x[0] + d * h[0], s.y[0] + d * h[1], s.yaw[0]], atol=1e-12)
        w, dw = s.yaw_rate[0], s.yaw_accel[0]
        assert kinematics[0, 0:2] @ h == pytest.approx(s.speed[0]) and kinematics[0, 0:2] @ n == pytest.approx(w * d)
        assert kinematics[0, 2:4] @ h == pytest.approx(s.accel[0] - w ** 2 * d)
        assert kinematics[0, 2:4] @ n == pytest.approx(s.speed[0] * w + dw * d)
        np.testing.assert_allclose(kinematics[0, 4:], [w, dw])
        back = bicycle.initial_state(pose, kinematics)
        for name in ("x", "y", "yaw", "speed", "accel", "yaw_rate", "yaw_accel"):
            np.testing.assert_allclose(getattr(back, name), getattr(s, name), atol=1e-12, err_msg=name)
        assert back.steering[0] == 0.0


def line_plan(x, y, yaw, speed, own_origin: bool = False, horizon: int = 30) -> Plan:
    """A 3 s plan from (x, y) [B] along the headings yaw [B] at the speeds [B]; ``own_origin``: with its pose at
    time 0 (as the devkit's log-future planner), else from 0.1 s (the tracker starts it at the ego's pose)."""
    times = DT * np.arange(0 if own_origin else 1, horizon + 1)
    c, si = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    ahead = speed[:, None] * times[None]
    poses = np.stack([x[:, None] + ahead * c, y[:, None] + ahead * si, np.broadcast_to(yaw[:, None], ahead.shape)], -1)
    return Plan(times, poses)


def pose(s: BicycleState) -> np.ndarray:
    return np.column_stack([s.x, s.y, s.yaw])


def test_a_straight_constant_speed_reference_is_tracked_without_error():
    tracker = LQRTracker()
    yaw, speed = np.array([0.0, 0.7, -2.5]), np.array([10.0, 3.0, 15.0])
    s = state(speed, yaw)
    for k in range(1, 51):
        s, now, kinematics = tracker.step(s, line_plan(s.x, s.y, yaw, speed), pose(s), 0.0)
        np.testing.assert_allclose(now[:, 0] * np.cos(yaw) + now[:, 1] * np.sin(yaw), speed * k * DT, atol=1e-9)
        np.testing.assert_allclose(-now[:, 0] * np.sin(yaw) + now[:, 1] * np.cos(yaw), 0.0, atol=1e-9)
        np.testing.assert_allclose(now[:, 2], yaw, atol=1e-12)
        np.testing.assert_allclose(kinematics, np.column_stack([speed * np.cos(yaw), speed * np.sin(yaw),
                                                                np.zeros((3, 4))]), atol=1e-9)


def test_from_a_lateral_offset_the_lateral_error_decays():
    """1 m left of a straight reference at 10 m/s: the LQR steers right at once and the error dies out (the
    devkit's gains weigh the heading error 10x the lateral one: a slow, lightly damped approach)."""
    tracker = LQRTracker()
    s = state(10.0, y=1.0)
    offsets, steering = [], []
    for _ in range(100):  # the line y = 0, from abreast of the ego
        s, now, _ = tracker.step(s, line_plan(s.x, 0 * s.y, 0 * s.yaw, np.array([10.0]), own_origin=True),
                                 pose(s), 0.0)
        offsets.append(now[0, 1])
        steering.append(s.steering[0])
    offsets = np.abs(offsets)
    assert steering[0] < 0.0 and offsets[0] == 1.0  # steers right; the first step moves along the old heading
    assert offsets[:20].max() <= 1.0 and offsets[10] < 0.9  # approaching, never moving away first
    assert offsets[-20:].max() < 0.1  # under a tenth of the offset after 8 s


def test_a_reference_below_the_stopping_velocity_brings_the_ego_to_rest():
    """Ego and reference both under stopping_velocity (0.2 m/s): the P controller a = -0.5 (v - v_ref) with no
    steering replaces the LQR; with the 0.2 s acceleration filter the speed decays without reversing."""
    tracker = LQRTracker()
    s = state(0.15, yaw=0.4)
    for _ in range(100):
        at_rest = Plan(DT * np.arange(1, 31), np.tile([s.x[0], s.y[0], 0.4], (1, 30, 1)))
        times = np.concatenate([[0.0], at_rest.times])
        reference = np.concatenate([np.array([[[s.x[0], s.y[0], 0.4]]]), at_rest.poses], axis=1)
        accel, rate = tracker.commands(s, times, reference, 0.0)
        assert accel[0] == pytest.approx(-0.5 * s.speed[0], abs=1e-12) and rate[0] == 0.0
        s, _, _ = tracker.step(s, at_rest, reference[:, 0], 0.0)
        assert s.speed[0] >= 0.0 and s.steering[0] == 0.0
    assert s.speed[0] < 0.005


def test_a_bad_ego_controller_is_a_one_line_input_error():
    with pytest.raises(InputError, match=r"simulation.ego_controller='pid': expected one of perfect, lqr$"):
        SimulationConfig(ego_controller="pid")


def test_log_replay_through_the_lqr_controller_stays_near_the_log(shards):
    """5 s of the sample's nuPlan scenes. The bound: within half a 3.5 m lane of the log at every frame, 0.3 m on
    average. The sample's logs switch curvature within a frame (a yaw rate of 0.5 rad/s on and off at 4-5 m/s)
    and the controller starts with its wheels straight (the devkit's initial state), which the devkit's lightly
    damped lateral LQR answers with overshoots of about a metre (measured 1.2 m at most, 0.22 m on average);
    the longitudinal LQR tracks the speed, not the position, so speed lag on a ramp stays as distance."""
    scenes = [replace(s, end=s.start + 50) for s in load_scenes(shards / "nuplan" / "mini", 20, 13, 20, None)]
    rollout = Simulator(InputSpec(), SimulationConfig(ego_controller="lqr")).run(scenes, LogReplayPolicy(DT), seed=0)
    error = np.linalg.norm(rollout.sim_pose[..., :2] - rollout.log_pose[..., :2], axis=-1)[rollout.simulated]
    assert error.max() > 0.1  # the controller, not the log, drove
    assert error.mean() < 0.3 and error.max() < 1.75


def test_the_perfect_controller_puts_the_ego_on_the_plan(shards):
    """ego_controller=perfect (the default) is the interpolation of the plan, bit for bit."""
    scenes = [replace(s, end=s.start + 20) for s in load_scenes(shards / "nuplan" / "mini", 20, 13, 20, None, 3)]
    rollout = Simulator(InputSpec(), SimulationConfig(ego_controller="perfect")).run(
        scenes, ConstantVelocityPolicy(0.2), seed=0, keep_plans=True)
    kinematics = np.zeros((len(scenes), len(KINEMATICS)))  # unused: a constant-velocity plan has no kinematics
    for t, plan in rollout.plans.items():
        expected, _ = _interpolate(plan, rollout.sim_pose[:, t], kinematics, DT)
        np.testing.assert_array_equal(rollout.sim_pose[:, t + 1], expected)
    assert len(rollout.plans) == 19

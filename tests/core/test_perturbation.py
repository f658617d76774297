"""BC-perturb's ego perturbation: the kinematic refit (core/perturbation.py) against an independent numpy
transcription of its unicycle, its return to the logged path, and the feature builder's perturbed samples (the
frame is the perturbed pose, the target its refit; probability 0 changes nothing)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scene_helpers import frame_of, straight_scene

from core.contract import InputSpec
from core.perturbation import EgoPerturbation, LoggedPath, perturbed_future, refit_future
from core.scene import SceneArrays
from pipelines.features import build_sample, ego_perturbation

P = EgoPerturbation(prob=1.0)
STEP_S, STRIDE, STEPS = 0.2, 2, 15


def curve(speed: float, curvature: float, frames: int = 120, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """A logged ego at constant speed on a constant-curvature arc from (10, -5) heading 0.3 rad: xy, yaw."""
    s = speed * dt * np.arange(frames)
    yaw = 0.3 + curvature * s
    if curvature == 0:
        xy = np.column_stack([10 + s * np.cos(0.3), -5 + s * np.sin(0.3)])
    else:
        xy = np.column_stack([10 + (np.sin(yaw) - np.sin(0.3)) / curvature,
                              -5 - (np.cos(yaw) - np.cos(0.3)) / curvature])
    return xy, yaw


def unicycle(start: np.ndarray, v0: float, accel: np.ndarray, curvature: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Independent transcription of the refit's model: constant acceleration and curvature per step, the arc length
    from the mean speed, the position along the step's mean heading."""
    x, y, yaw, v = float(start[0]), float(start[1]), float(start[2]), v0
    out = []
    for a, k, h in zip(accel, curvature, dt, strict=True):
        v_next = v + a * h
        ds = (v + v_next) / 2 * h
        x += ds * math.cos(yaw + k * ds / 2)
        y += ds * math.sin(yaw + k * ds / 2)
        yaw += k * ds
        v = v_next
        out.append((x, y, yaw))
    return np.array(out)


def path_distance(point: np.ndarray, xy: np.ndarray) -> float:
    """Distance from a point to the polyline xy (numpy, segment by segment)."""
    best = np.inf
    for a, b in zip(xy[:-1], xy[1:], strict=True):
        w = np.clip(np.dot(point - a, b - a) / np.dot(b - a, b - a), 0, 1)
        best = min(best, float(np.linalg.norm(a + w * (b - a) - point)))
    return best


@pytest.mark.parametrize("speed, curvature, offset", [(8.0, 0.02, (1.5, 0.5, 0.5)), (12.0, 0.0, (-1.5, -0.8, -0.6)),
                                                      (5.0, 0.06, (0.0, 1.0, 0.3))])
def test_the_refit_obeys_the_kinematic_model_and_returns_to_the_logged_path(speed, curvature, offset):
    xy, yaw = curve(speed, curvature)
    t = 10
    future = t + STRIDE * np.arange(1, STEPS + 1)
    times = 0.1 * np.arange(len(xy))
    start, poses = perturbed_future(xy, yaw, speed, t, future, times, np.array(offset), P)
    lon, lat, dyaw = offset
    c, s = math.cos(yaw[t]), math.sin(yaw[t])
    np.testing.assert_allclose(start, [xy[t, 0] + c * lon - s * lat, xy[t, 1] + s * lon + c * lat, yaw[t] + dyaw])
    # the same refit with its controls exposed: replayed by the transcription from the perturbed pose
    refit = refit_future(start, speed, LoggedPath(xy[t: 2 * future[-1] - t + 1], yaw[t]), future - t,
                         np.full(STEPS, STEP_S), P)
    np.testing.assert_allclose(refit.poses, poses)
    np.testing.assert_allclose(unicycle(start, speed, refit.accelerations, refit.curvatures, np.full(STEPS, STEP_S)),
                               poses, atol=1e-9)
    assert (np.abs(refit.curvatures) <= P.max_curvature + 1e-12).all()
    assert ((refit.accelerations >= P.accel_min - 1e-9) & (refit.accelerations <= P.accel_max + 1e-9)).all()
    # from the poses alone: every step moves along its mean heading (no sideways motion) and turns within the limit
    chain = np.vstack([start, poses])
    step = np.diff(chain[:, :2], axis=0)
    mean_heading = (chain[:-1, 2] + chain[1:, 2]) / 2
    np.testing.assert_allclose(np.arctan2(step[:, 1], step[:, 0]), mean_heading, atol=1e-9)
    assert (np.abs(np.diff(chain[:, 2])) <= P.max_curvature * np.linalg.norm(step, axis=1) + 1e-9).all()
    # back on the logged path by the horizon's end, heading along it, and close to the logged ego in time
    assert path_distance(poses[-1, :2], xy) < 0.3
    assert abs(poses[-1, 2] - yaw[future[-1]]) < 0.1
    assert np.linalg.norm(poses[-1, :2] - xy[future[-1]]) < 1.0
    # and it started off it
    assert path_distance(poses[0, :2], xy) > 0.1


def test_a_logged_ego_that_hardly_moves_is_not_perturbed():
    xy, yaw = curve(1.0, 0.0)  # 3 m in 3 s: less than min_travel_m
    future = 10 + STRIDE * np.arange(1, STEPS + 1)
    assert perturbed_future(xy, yaw, 1.0, 10, future, 0.1 * np.arange(len(xy)), np.array([1.0, 0.5, 0.3]), P) is None


class FixedOffset(EgoPerturbation):
    """Always the same offset: the sample's frame is then known without the generator's draws."""

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([1.2, -0.6, 0.4])


def test_a_perturbed_sample_is_in_the_perturbed_frame_with_the_refit_as_target():
    scene: SceneArrays = straight_scene(speed=8.0)
    cfg = InputSpec(causal_len=1, frame="ego", ego_mode="position")
    t = 20
    out = build_sample(scene, t, cfg, 0.0, np.random.default_rng(0), ego_perturbation=FixedOffset(prob=1.0))
    logged = build_sample(scene, t, cfg, 0.0, np.random.default_rng(0))
    # the perturbed pose: 1.2 m ahead and 0.6 m to the right of the logged ego (heading 0), turned by 0.4 rad
    origin, heading = scene.ego_xy[t] + [1.2, -0.6], 0.4
    np.testing.assert_allclose(out["agents"][0, 0, -1, :2], frame_of([120.0, 33.0], origin, heading), atol=1e-5)
    np.testing.assert_allclose(out["lanes"][0, 0, 0, :2], frame_of(scene.lanes[0, 0, :2], origin, heading),
                               atol=1e-5)
    np.testing.assert_allclose(out["ego_state0"][:4], [0, 0, 0, logged["ego_state0"][3]], atol=1e-5)
    np.testing.assert_allclose(out["ego"][0], logged["ego"][0])  # the ego input says nothing (position 0, 0)
    # the target: the refit in the perturbed frame, starting from its origin, back on the logged line y = 30
    target = out["target"].astype(np.float64)
    c, s = math.cos(heading), math.sin(heading)
    world = np.column_stack([origin[0] + c * target[:, 0] - s * target[:, 1],
                             origin[1] + s * target[:, 0] + c * target[:, 1], heading + target[:, 2]])
    first = world[0, :2] - origin
    assert abs(math.atan2(first[1], first[0]) - (heading + world[0, 2]) / 2) < 1e-4  # leaves along its heading
    assert abs(world[-1, 1] - 30.0) < 0.3 and abs(world[-1, 2]) < 0.1
    assert out["target_mask"].all() and not np.allclose(target, logged["target"])


def test_probability_zero_leaves_every_sample_unchanged():
    scene = straight_scene(speed=8.0)
    cfg = InputSpec(causal_len=3, frame="ego")
    assert ego_perturbation({"ego_perturb": {"prob": 0.0}}) is None and ego_perturbation({}) is None
    for t in (0, 10, 25):
        base = build_sample(scene, t, cfg, 0.5, np.random.default_rng(t), per_position=True)
        for perturbation in (None, EgoPerturbation(prob=0.0)):
            same = build_sample(scene, t, cfg, 0.5, np.random.default_rng(t), per_position=True,
                                ego_perturbation=perturbation)
            assert base.keys() == same.keys()
            for key in base:
                np.testing.assert_array_equal(base[key], same[key], err_msg=key)


def test_half_the_samples_are_perturbed_and_the_older_frames_keep_the_logged_ego():
    scene = straight_scene(speed=8.0)
    cfg = InputSpec(causal_len=2, causal_interval=2, frame="ego")
    perturbation = ego_perturbation({"ego_perturb": {"prob": 0.5}})
    moved = 0
    for seed in range(200):
        base = build_sample(scene, 20, cfg, 0.0, np.random.default_rng(seed), per_position=True)
        out = build_sample(scene, 20, cfg, 0.0, np.random.default_rng(seed), per_position=True,
                           ego_perturbation=perturbation)
        np.testing.assert_array_equal(out["agents"][0], base["agents"][0])  # frame 18: the logged ego's
        np.testing.assert_array_equal(out["frame_target"][0], base["frame_target"][0])
        np.testing.assert_array_equal(out["frame_target"][-1], out["target"])
        moved += not np.array_equal(out["target"], base["target"])
    assert 70 < moved < 130

"""A hand-made straight-road scene and an independent frame transform, shared by the feature builder's, the
perturbation's and Vector-Chauffeur's tests."""

from __future__ import annotations

import numpy as np

from core.scene import LightState
from pipelines.features import index_scene

F = 60  # frames at 10 Hz


def straight_scene(speed: float = 5.0, goal=(400.0, 30.0)):
    """Ego drives along +x at constant speed; agent 7 parked at (20, 3); agent 9 far away; one lane with a light."""
    t = np.arange(F) * 0.1
    ego_xy = np.column_stack([100.0 + speed * t, np.full(F, 30.0)])
    frames = np.concatenate([np.arange(F), np.arange(F)])
    tracks = np.concatenate([np.full(F, 7), np.full(F, 9)])
    agent_xy = np.concatenate([np.tile([120.0, 33.0], (F, 1)), np.tile([900.0, 30.0], (F, 1))])
    order = np.argsort(frames, kind="stable")
    lane_center = np.column_stack([np.linspace(90, 190, 20), np.full(20, 30.0)])
    lane = np.concatenate([lane_center, lane_center + [0, 1.75], lane_center - [0, 1.75]], axis=1)[None]
    return index_scene(
        ego_xy=ego_xy, ego_yaw=np.zeros(F), timestamp_ns=(t * 1e9).astype(np.int64), goal=goal,
        agent_frame=frames[order], agent_track=tracks[order], agent_xy=agent_xy[order],
        agent_yaw=np.full(2 * F, 0.5, np.float32), agent_velocity=np.zeros((2 * F, 2), np.float32),
        agent_category=np.ones(2 * F, np.int8), agent_extent=np.tile([4.5, 1.9], (2 * F, 1)),
        light_frame=np.array([10], np.int32),
        light_lane_index=np.array([0]), light_state=np.array([LightState.RED], np.int8),
        lane_geometry=lane, lane_has_light=np.array([True]), crosswalks=np.zeros((0, 13, 2)), margin_m=80.0)


def frame_of(points, origin, heading):
    """Independent transcription: rotate (p - o) by -heading."""
    c, s = np.cos(heading), np.sin(heading)
    d = np.asarray(points) - origin
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)

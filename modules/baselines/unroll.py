"""UrbanDriver's differentiable simulator: a policy drives itself through a logged causal window, each frame's
scene re-expressed in the ego pose it *predicted* rather than the logged one.

The window (``model.inputs.frame: ego``, ``causal_interval`` = one plan step, ``frame_targets``) gives every
frame u its scene and its logged future in its own logged-ego frame. The unroll keeps ``pose[u]``: where the policy
has driven the ego, in logged frame u's coordinates (identity at the first valid frame). Moving the inputs and the
future into that pose is a rigid transform of the features (``reexpress``: the map and the other agents replay the
log; only the viewpoint changes), so the whole rollout is one differentiable function of the policy's outputs:
gradients of a late frame's loss reach the plans of the earlier frames through ``pose`` (back-propagation through
time) unless ``detach`` cuts them.

Feature layout (``pipelines/features.py``): agents (x, y, cos yaw, sin yaw, vx, vy, category + 1), lanes
(centre x, y, left x, y, right x, y, four light columns), crosswalks (x, y, dx, dy, 1). The ego vector of
``ego_mode: position`` in its own frame is the constant (0, 0, 0, 0, 0, 0, 1) and needs no transform.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

from core.geometry import from_frame, points_to_frame, to_frame
from modules.batch import SCENE_KEYS, PhysVarMixBatch

# Per feature: the first columns of its (x, y) point pairs (translated and rotated) and of its direction pairs
# (rotated only); every other column (lights, category, the crosswalk's constant) is left as it is.
LAYOUT: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
    "agents": ((0,), (2, 4)),
    "lanes": ((0, 2, 4), ()),
    "crosswalks": ((0,), (2,)),
}
FEATURE_DIMS = {"agents": 7, "lanes": 10, "crosswalks": 5}  # the widths LAYOUT describes

# (one frame's scene inputs, SCENE_KEYS [B, ...]) -> the plan [B, T, 3] in that frame
FramePolicy = Callable[[dict[str, Tensor]], Tensor]


def compose(pose: Tensor, local: Tensor) -> Tensor:
    """Poses [B, 3]: ``local`` [B, 3], given in the frame of ``pose`` [B, 3], in the frame ``pose`` is given in."""
    return from_frame(local[:, None], pose)[:, 0]


def relative(pose: Tensor, other: Tensor) -> Tensor:
    """Poses [B, 3]: ``other`` [B, 3] in the frame of ``pose`` [B, 3] (both given in one frame)."""
    return to_frame(other[:, None], pose)[:, 0]


def point_masks(frame: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Which entries of each feature hold data [B, N, M]: agent history rows with any non-zero column (unseen
    timesteps and padded agents are all zeros), lane and crosswalk points valid by their point and polyline masks."""
    return {"agents": frame["agents"].ne(0).any(dim=-1),
            "lanes": frame["lanes_point_mask"] & frame["lanes_mask"][..., None],
            "crosswalks": frame["crosswalks_point_mask"] & frame["crosswalks_mask"][..., None]}


def reexpress(frame: Mapping[str, Tensor], pose: Tensor) -> dict[str, Tensor]:
    """One frame's scene inputs (SCENE_KEYS, [B, ...] each) seen from ``pose`` [B, 3] (x, y, yaw in that frame):
    points translated and rotated, directions rotated, padded entries exactly zero; masks and ego unchanged."""
    out = dict(frame)
    batch = pose.shape[0]
    turn = torch.cat([torch.zeros_like(pose[:, :2]), pose[:, 2:]], dim=1)  # the rotation alone
    for key, mask in point_masks(frame).items():
        features = frame[key]
        moved = features.clone()
        points, directions = LAYOUT[key]
        for columns, frame_pose in ((points, pose), (directions, turn)):
            for c in columns:
                pairs = features[..., c:c + 2]
                moved[..., c:c + 2] = points_to_frame(pairs.reshape(batch, -1, 2), frame_pose).view(pairs.shape)
        out[key] = torch.where(mask[..., None], moved, torch.zeros_like(moved))
    return out


@dataclass
class Unroll:
    """A policy driven through a window of L frames: every frame's plan in its predicted frame, its logged future
    in the same frame, and the predicted pose of every frame in its logged frame."""

    trajectories: Tensor  # [B, L, T, 3] frame u's plan, in the ego pose predicted for frame u
    targets: Tensor  # [B, L, T, 3] frame u's logged future, in the same predicted pose
    target_mask: Tensor  # bool [B, L, T] (False for every step of a padded frame)
    poses: Tensor  # [B, L, 3] the predicted pose of frame u in logged frame u's coordinates (identity: the log)


def unroll(policy: FramePolicy, batch: PhysVarMixBatch, detach: bool = False) -> Unroll:
    """Drive ``policy`` through the batch's window, oldest frame first. Frames before the scene start (frame_mask
    False) stay on the log; from the first valid frame, frame u+1's pose is frame u's composed with its plan's
    first step, seen from logged frame u+1 (whose pose in frame u is the logged future's first step: the window's
    frames are one plan step apart). ``detach``: no gradient through the poses (no back-propagation through time)."""
    frame_mask, frame_target = batch["frame_mask"], batch["frame_target"]
    identity = frame_target.new_zeros(frame_mask.shape[0], 3)
    pose, poses, plans, targets = identity, [], [], []
    for u in range(frame_mask.shape[1]):
        if u > 0:  # frame u - 1 valid: drive on; else frame u is the first valid one (or padding): the log
            driven = relative(frame_target[:, u - 1, 0], compose(pose, plans[-1][:, 0]))
            pose = torch.where(frame_mask[:, u - 1, None], driven, identity)
        if detach:
            pose = pose.detach()
        frame = reexpress({key: batch[key][:, u] for key in SCENE_KEYS}, pose)
        poses.append(pose)
        plans.append(policy(frame))
        targets.append(to_frame(frame_target[:, u], pose))
    return Unroll(torch.stack(plans, 1), torch.stack(targets, 1), batch["frame_target_mask"], torch.stack(poses, 1))


def discounts(frame_mask: Tensor, discount: float) -> Tensor:
    """[B, L]: discount ** (frames since the first valid one) on valid frames, 0 on padded ones."""
    since_start = frame_mask.long().cumsum(dim=1) - 1
    return torch.where(frame_mask, discount ** since_start.clamp_min(0).to(torch.float32), 0.0)

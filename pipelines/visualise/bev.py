"""Bird's-eye-view rendering in world coordinates, centred on the ego: lanes (grey, between their boundaries),
crosswalks (orange), agents (blue boxes), the ego (red box), the ground-truth future (dashed green, ending in a
circle) and, for closed loop, the plan: mode means labelled with their weight, NMS samples (dotted) and the
executed plan (thick). Every element class is one matplotlib collection or line, tagged with a ``gid``
(``lanes``, ``crosswalks``, ``agents``, ``ego``, ``future``, ``future_end``, ``modes``, ``mode_prob``,
``samples``, ``plan``; rollouts add ``log_ego``, ``trail``, ``log``, ``sim``) so tests and notebooks can find it.

Figures are ``matplotlib.figure.Figure`` objects (no pyplot, so no GUI backend and no global state); files
appear under their final name only when complete.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from matplotlib.animation import PillowWriter
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure

from core.atomic import atomic_path
from modules.metrics.boxes import box_corners, footprint_boxes

if TYPE_CHECKING:  # annotations only: importing the policies and the metrics would load the model and scipy
    from core.scene import SceneArrays
    from pipelines.closed_loop.footprint import EgoFootprint
    from pipelines.closed_loop.policy import Plan
    from pipelines.closed_loop.scenes import EvalScene
    from pipelines.closed_loop.simulator import Rollout

FUTURE_STEPS = 30  # ground truth drawn: the next 3 s of logged poses at 10 Hz
PANEL_IN = 4.8  # inches per panel


def render_frame(ax: Axes, scene: SceneArrays, t: int, ego_pose: np.ndarray, footprint: EgoFootprint,
                 plan_index: int | None = None, plan: Plan | None = None, future: np.ndarray | None = None,
                 extent_m: float = 100.0, title: str | None = None, agents: np.ndarray | None = None) -> Axes:
    """Draw frame ``t`` of a scene with the ego at ``ego_pose`` (x, y, yaw world) on ``ax``, an ``extent_m``
    square window around the ego; ``future`` [T, 2] is the ground truth, ``plan`` row ``plan_index`` the plan."""
    pose = np.asarray(ego_pose, np.float64)
    lo, hi = pose[:2] - extent_m / 2, pose[:2] + extent_m / 2
    lanes = np.concatenate([scene.lanes[:, :, 2:4], scene.lanes[:, ::-1, 4:6]], axis=1)  # left, then right back
    _polygons(ax, _inside(lanes, lo, hi), "lanes", facecolor="grey", edgecolor="dimgrey", alpha=0.3,
              linewidth=0.4, zorder=1)
    _polygons(ax, _inside(scene.crosswalks, lo, hi), "crosswalks", facecolor="orange", edgecolor="darkorange",
              alpha=0.6, linewidth=0.4, zorder=2)
    if agents is None:  # the logged agents of frame t; a rollout passes its own (reactive agents move)
        rows = scene.slot[t][scene.slot[t] >= 0]
        agents = np.column_stack([scene.agent_xy[rows], scene.agent_yaw[rows], scene.agent_extent[rows]])
    boxes = agents
    _polygons(ax, _inside(_corners(boxes), lo, hi), "agents", facecolor="tab:blue", edgecolor="navy", alpha=0.5,
              linewidth=0.5, zorder=3)
    if future is not None and len(future):
        ax.plot(future[:, 0], future[:, 1], linestyle="--", color="green", linewidth=1.5, zorder=4, gid="future")
        ax.plot(future[-1:, 0], future[-1:, 1], marker="o", color="green", markersize=5, zorder=4,
                gid="future_end")
    if plan is not None:
        if plan_index is None:
            raise ValueError("a plan needs plan_index (its row in the batch)")
        _plan(ax, plan, plan_index)
    _polygons(ax, ego_corners(pose, footprint)[None], "ego", facecolor="red", edgecolor="darkred", alpha=0.85,
              linewidth=0.8, zorder=6)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.ticklabel_format(useOffset=False, style="plain")  # world coordinates as they are (UTM for nuPlan)
    ax.tick_params(labelsize=6)
    if title is not None:
        ax.set_title(title, fontsize=8)
    return ax


def ego_corners(pose: np.ndarray, footprint: EgoFootprint) -> np.ndarray:
    """[4, 2] world corners of the ego box at ``pose``, the same box the collision metric checks."""
    box = footprint_boxes(torch.as_tensor(pose, dtype=torch.float64), footprint.length, footprint.width,
                          footprint.centre_offset)
    return box_corners(box).numpy()


def render_scene_frames(scene: SceneArrays, frames: list[int], footprint: EgoFootprint, path: Path,
                        future_steps: int = FUTURE_STEPS, title: str | None = None, plan: Plan | None = None) -> Path:
    """A PNG with one panel per frame of a logged scene: the logged ego and its next ``future_steps`` poses,
    and the model's prediction at each frame if given (``plan`` row i for ``frames[i]``)."""
    n = scene.num_frames
    if not frames:
        raise ValueError("no frames to render")
    outside = [t for t in frames if not 0 <= t < n]
    if outside:
        raise ValueError(f"frame {outside[0]} is out of range: the scene has {n} frames (0..{n - 1})")
    fig, axes = _panels(len(frames))
    for i, (ax, t) in enumerate(zip(axes, frames, strict=True)):
        seconds = scene.timestamp_s[t] - scene.timestamp_s[0]
        render_frame(ax, scene, t, np.append(scene.ego_xy[t], scene.ego_yaw[t]), footprint,
                     plan_index=None if plan is None else i, plan=plan,
                     future=scene.ego_xy[t + 1: t + 1 + future_steps], title=f"frame {t} ({seconds:.1f} s)")
    if title is not None:
        fig.suptitle(title, fontsize=9)
    return _save_png(fig, Path(path))


def animate_rollout(path: Path, scene: EvalScene, rollout: Rollout, row: int, footprint: EgoFootprint,
                    every: int = 2, fps: int = 10) -> Path:
    """A GIF of one rollout row, frames ``scene.start .. scene.end - 1`` step ``every``: the simulated ego,
    the logged ego as a faded outline (the divergence), the logged future, the latest plan and the trail."""
    _check_row(scene, rollout, row)
    frames = range(scene.start, scene.end, every)
    if not frames:
        raise ValueError(f"scene {scene.scene_id} has no simulated frames ({scene.start}..{scene.end - 1})")
    planned = np.array(sorted(rollout.plans), dtype=int)
    fig = Figure(figsize=(6, 6), dpi=80, layout="constrained")
    ax = fig.add_subplot()
    writer = PillowWriter(fps=fps)
    with atomic_path(Path(path)) as tmp, writer.saving(fig, tmp, dpi=fig.dpi):
        for t in frames:
            ax.clear()
            latest = np.searchsorted(planned, t, side="right") - 1
            plan = rollout.plans[int(planned[latest])] if latest >= 0 else None
            render_frame(ax, scene.arrays, t, rollout.sim_pose[row, t], footprint, plan_index=row, plan=plan,
                         future=_log_future(rollout, row, t),
                         title=f"{scene.scene_id}  frame {t} ({rollout.time_s[row, t]:.1f} s)",
                         agents=_agents(rollout, row, t))
            _log_outline(ax, rollout.log_pose[row, t], footprint)
            trail = rollout.sim_pose[row, scene.start: t + 1, :2]
            ax.plot(trail[:, 0], trail[:, 1], color="red", linewidth=1.2, alpha=0.8, zorder=5, gid="trail")
            writer.grab_frame()
    return Path(path)


def plot_rollout_overview(path: Path, scenes: list[EvalScene], rollout: Rollout, rows: list[int],
                          footprint: EgoFootprint) -> Path:
    """A PNG, one panel per rollout row (``scenes`` aligned with the rollout's rows): the final frame, the
    whole simulated trajectory (red) and the logged one (dashed green), the window widened to hold both."""
    if not rows:
        raise ValueError("no rows to plot")
    fig, axes = _panels(len(rows))
    for ax, b in zip(axes, rows, strict=True):
        scene = scenes[b]
        _check_row(scene, rollout, b)
        t = scene.end - 1
        pose = rollout.sim_pose[b, t]
        sim = rollout.sim_pose[b, : scene.end, :2]
        log = rollout.log_pose[b, rollout.log_valid[b], :2]
        reach = np.abs(np.concatenate([sim, log]) - pose[:2]).max()
        render_frame(ax, scene.arrays, t, pose, footprint, extent_m=max(100.0, 2 * reach + 10.0),
                     agents=_agents(rollout, b, t),
                     title=f"{scene.scene_id}  final frame {t}")
        _log_outline(ax, rollout.log_pose[b, t], footprint)
        ax.plot(log[:, 0], log[:, 1], linestyle="--", color="green", linewidth=1.2, zorder=4, gid="log")
        ax.plot(sim[:, 0], sim[:, 1], color="red", linewidth=1.5, zorder=5, gid="sim")
    return _save_png(fig, Path(path))


def _plan(ax: Axes, plan: Plan, b: int) -> None:
    modes, probs, samples = (plan.extras.get(k) for k in ("modes", "mode_probs", "samples"))
    if modes is not None:
        ax.add_collection(LineCollection(modes[b], colors="mediumpurple", linewidths=0.9, zorder=5, gid="modes"))
        if probs is not None:
            for (x, y), p in zip(modes[b][:, -1], probs[b], strict=True):
                ax.text(x, y, f"{p:.2f}", fontsize=6, color="indigo", clip_on=True, zorder=7, gid="mode_prob")
    if samples is not None:
        ax.add_collection(LineCollection(samples[b], colors="tab:cyan", linewidths=0.8, linestyles="dotted",
                                         zorder=5, gid="samples"))
    ax.plot(plan.poses[b, :, 0], plan.poses[b, :, 1], color="darkviolet", linewidth=2.5, zorder=5, gid="plan")


def _log_outline(ax: Axes, pose: np.ndarray, footprint: EgoFootprint) -> None:
    _polygons(ax, ego_corners(pose, footprint)[None], "log_ego", facecolor="none", edgecolor="red", alpha=0.4,
              linewidth=1.0, linestyle="--", zorder=6)


def _agents(rollout: Rollout, row: int, t: int) -> np.ndarray:
    """The agents of a rollout's frame as simulated (the log's, or reactive ones)."""
    return rollout.agent_boxes[row, t][rollout.agent_valid[row, t]]


def _log_future(rollout: Rollout, row: int, t: int) -> np.ndarray:
    span = slice(t + 1, t + 1 + FUTURE_STEPS)
    return rollout.log_pose[row, span, :2][rollout.log_valid[row, span]]


def _check_row(scene: EvalScene, rollout: Rollout, row: int) -> None:
    if rollout.scene_ids[row] != scene.scene_id:
        raise ValueError(f"row {row} of the rollout is scene {rollout.scene_ids[row]}, not {scene.scene_id}")


def _corners(boxes: np.ndarray) -> np.ndarray:
    """Boxes [n, 5] (x, y, yaw, length, width) -> corners [n, 4, 2]."""
    return box_corners(torch.as_tensor(boxes, dtype=torch.float64)).numpy()


def _inside(polygons: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The polygons [n, k, 2] whose bounding box overlaps the window [lo, hi]."""
    keep = (polygons.max(axis=1) >= lo).all(axis=1) & (polygons.min(axis=1) <= hi).all(axis=1)
    return polygons[keep]


def _polygons(ax: Axes, polygons: np.ndarray, gid: str, **style) -> None:
    ax.add_collection(PolyCollection(list(polygons), closed=True, gid=gid, **style))


def _panels(n: int) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=(PANEL_IN * n, PANEL_IN + 0.3), dpi=100, layout="constrained")
    return fig, list(fig.subplots(1, n, squeeze=False)[0])


def _save_png(fig: Figure, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path

"""Scores rollouts with the closed-loop metrics: one set of torchmetrics per seed (they reduce over DDP
ranks in ``compute``), and the per-scene values for the per-scene table; with a ``NuplanScorer``, nuPlan's
closed-loop score and its sub-metrics per scene too (``nuplan_*`` columns: they are means over scenes, which the
report takes from the gathered per-scene rows, not from a torchmetric)."""

from __future__ import annotations

from typing import Protocol

import numpy as np
import shapely
import torch

from modules.metrics.boxes import box_corners, footprint_boxes
from modules.metrics.closed_loop import (
    CollisionRate,
    ComfortViolationRate,
    DiscomfortRate,
    DistanceToReferenceRate,
    DrivableAreaRate,
    L2Error,
    LateralDeviationRate,
)
from modules.metrics.l5kit_collision import L5KitFailureRate, l5kit_failed_under
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.nuplan_score import NuplanScorer
from pipelines.closed_loop.simulator import Rollout

# l5kit's closed-loop accounting (modules/metrics/l5kit_collision.py): the scenes counted under each collision
# validator, and under any of its five validators; a scene counts once, under the validator failing first.
L5KIT = {"collision_l5kit_front": "collision_front", "collision_l5kit_rear": "collision_rear",
         "collision_l5kit_side": "collision_side", "l5kit_failed": None}


class DrivableMap(Protocol):
    """One map's drivable area as the simulator's scoring reads it; a dataset provides it (nuPlan's:
    ``pipelines.datasets.nuplan.drivable.DrivableArea``), so this room reads no release."""

    geometry: shapely.Geometry

    def outside_m(self, points: np.ndarray) -> np.ndarray:
        """points (..., 2) world -> (...) metres outside the drivable area (0 inside)."""
        ...


class RolloutScorer:
    """Metric names are the report's keys without ``_pct`` / ``_m``; ``offroad`` is the dataset's primary
    definition (``lateral`` for Lyft, ``drivable`` for nuPlan); ``l5kit_horizon_frames`` cuts l5kit's accounting
    to a scene's first evaluated frames (50: l5kit's notebooks; None: the whole scene); ``nuplan`` adds nuPlan's
    closed-loop score per scene (``pipelines.closed_loop.nuplan_score``; ``update`` then needs the scenes)."""

    def __init__(self, footprint: EgoFootprint, frame_s: float, offroad: str,
                 drivable: dict[str, DrivableMap] | None = None, lateral_m: float = 2.0,
                 l5kit_m: float = 4.0, drivable_m: float = 0.3, discomfort_mps2: float = 3.0,
                 l5kit_horizon_frames: int | None = None, nuplan: NuplanScorer | None = None) -> None:
        if offroad not in ("lateral", "drivable"):
            raise ValueError(f"offroad must be lateral or drivable, got {offroad!r}")
        if offroad == "drivable" and not drivable:
            raise ValueError("offroad=drivable needs the maps' drivable areas")
        self.footprint, self.offroad, self.drivable = footprint, offroad, drivable or {}
        self.l5kit_horizon_frames = l5kit_horizon_frames
        self.nuplan = nuplan
        self.device = torch.device("cpu")
        self.metrics = {
            "collision": CollisionRate(footprint.length, footprint.width, footprint.centre_offset),
            "offroad_lateral": LateralDeviationRate(lateral_m),
            "offroad_l5kit": DistanceToReferenceRate(l5kit_m),
            "discomfort": DiscomfortRate(frame_s, discomfort_mps2),
            "comfort_violation": ComfortViolationRate(frame_s),
            "l2": L2Error(),
            **{name: L5KitFailureRate(validator) for name, validator in L5KIT.items()},
        }
        if self.drivable:
            self.metrics["offroad_drivable"] = DrivableAreaRate(drivable_m)

    def to(self, device: torch.device | str) -> RolloutScorer:
        """Metric states on the device of the process group (NCCL reduces CUDA tensors only)."""
        self.device = torch.device(device)
        for m in self.metrics.values():
            m.to(self.device)
        return self

    def arguments(self, rollout: Rollout) -> dict[str, tuple[torch.Tensor, ...]]:
        """Each metric's update arguments for a rollout (tensors, float64)."""
        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(array, device=self.device)

        t = {"sim": tensor(rollout.sim_pose), "log": tensor(rollout.log_pose), "log_valid": tensor(rollout.log_valid),
             "mask": tensor(rollout.mask), "simulated": tensor(rollout.simulated),
             "agents": tensor(rollout.agent_boxes), "agents_valid": tensor(rollout.agent_valid)}
        args = {
            "collision": (t["sim"], t["agents"], t["agents_valid"], t["mask"]),
            "offroad_lateral": (t["sim"][..., :2], t["log"][..., :2], t["log_valid"], t["mask"]),
            "offroad_l5kit": (t["sim"][..., :2], t["log"][..., :2], t["log_valid"], t["mask"]),
            "discomfort": (t["sim"][..., :2], t["mask"]),
            "comfort_violation": (t["sim"], t["mask"]),
            "l2": (t["sim"][..., :2], t["log"][..., :2], t["simulated"]),
            **dict.fromkeys(L5KIT, (self.l5kit_under(rollout, t),)),
        }
        if "offroad_drivable" in self.metrics:
            args["offroad_drivable"] = (tensor(self.corner_outside(rollout)), t["mask"])
        return args

    def l5kit_under(self, rollout: Rollout, t: dict[str, torch.Tensor]) -> torch.Tensor:
        """[B]: the l5kit validator each scene counts under (-1: none), computed once for the four rates."""
        if rollout.agent_category is None:
            raise ValueError("l5kit's collision accounting needs the rollout's agent_category")
        f = self.footprint
        ego = footprint_boxes(t["sim"], f.length, f.width, f.centre_offset)
        return l5kit_failed_under(ego, t["sim"][..., :2], t["log"][..., :2], t["agents"], t["agents_valid"],
                                  torch.as_tensor(rollout.agent_category, device=self.device), t["mask"],
                                  self.l5kit_horizon_frames)

    def corner_outside(self, rollout: Rollout) -> np.ndarray:
        """[B, T, 4] metres each footprint corner lies outside its map's drivable area."""
        f = self.footprint
        corners = box_corners(footprint_boxes(torch.as_tensor(rollout.sim_pose), f.length, f.width,
                                              f.centre_offset)).numpy()
        return np.stack([self.drivable[m].outside_m(c) for m, c in zip(rollout.map_ids, corners, strict=True)])

    def update(self, rollout: Rollout, scenes: list | None = None) -> dict[str, np.ndarray]:
        """Add a rollout to the metrics; returns its per-scene values (rates as 0/1, means as values; with
        ``nuplan``, the ``nuplan_*`` columns of the rollout's ``scenes``, the ``EvalScene``s it simulated)."""
        if self.nuplan is not None and scenes is None:
            raise ValueError("nuPlan's score needs the rollout's scenes: update(rollout, scenes)")
        args = self.arguments(rollout)
        per_scene = {}
        for name, metric in self.metrics.items():
            metric.update(*args[name])
            per_scene[name] = metric.last_per_scene.double().cpu().numpy()
        first = self.metrics["collision"].last_first_collision.cpu().numpy()
        per_scene["first_collision_s"] = np.where(
            first >= 0, rollout.time_s[np.arange(len(first)), np.maximum(first, 0)], np.nan)
        per_scene["offroad"] = per_scene[f"offroad_{self.offroad}"]
        if self.nuplan is not None:
            per_scene.update(self.nuplan.score(rollout, scenes))
        return per_scene

    def compute(self) -> dict[str, float]:
        """Report values (every rank gets the reduced ones): ``<name>_pct`` for rates, ``l2_m``."""
        out = {("l2_m" if name == "l2" else f"{name}_pct"): float(m.compute()) for name, m in self.metrics.items()}
        out["offroad_pct"] = out[f"offroad_{self.offroad}_pct"]
        return out

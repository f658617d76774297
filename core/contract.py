"""The data-model contract: what the feature builder produces and the model reads, in one place and one set of
names. ``InputSpec`` is the model config's ``model.inputs`` plus the feature radii of ``conf/features``; the feature
builder (pipelines/features.py), the datamodule, the simulator and every model take it. The tensors themselves are
described in ``modules/batch.py`` (the batch) and docs/shards.md (the stored features).

Why one home: the builder and the model held the same fields under different names (``max_agents`` /
``num_agents``, ``history_frames`` / ``agent_history``, ``max_lanes`` / ``num_lanes``) and a function translated;
the frame names, the ego-pose width, the raster geometry and the MPC state width sat in four files of both layers.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from core.errors import InputError

FRAMES = ("goal", "ego")  # the sample frame's x-axis: towards the goal (the paper's) | along the ego's heading (l5kit)
EGO_POSE_DIM = 5  # ego_mode history: x, y, cos yaw, sin yaw, 1 per pose
# The raster's map layers (pipelines/raster.py), after the agents' and the ego's channels.
MAP_CHANNELS = ("drivable", "lanes", "lanes_green", "lanes_yellow", "lanes_red", "crosswalks")
# The MPC state (modules/mpc.py): x, y, psi, v_x, v_y (along / across the heading), psi_dot, a_x, a_y, psi_ddot.
STATE_DIM = 9


@dataclass(frozen=True)
class RasterConfig:
    """``model.inputs.raster``: the image's geometry, what it draws, and the ego's box (the dataset's footprint:
    the pose is ``ego_centre_offset`` metres behind the box centre, nuPlan's rear axle)."""

    size_px: int = 224
    pixel_m: float = 0.5
    ego_center: tuple[float, float] = (0.25, 0.5)
    history_frames: int = 5  # older frames drawn besides the current one (l5kit's history_num_frames)
    history_stride: int = 1  # stored frames between two drawn frames (1: 0.1 s at 10 Hz)
    ego_history: bool = False  # draw the ego's older boxes too (l5kit's render_ego_history)
    ego_length: float = 4.87
    ego_width: float = 1.85
    ego_centre_offset: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "ego_center", tuple(float(c) for c in self.ego_center))
        checks = {"size_px": self.size_px >= 1, "pixel_m": self.pixel_m > 0,
                  "ego_center": len(self.ego_center) == 2 and all(0.0 <= c <= 1.0 for c in self.ego_center),
                  "history_frames": self.history_frames >= 0, "history_stride": self.history_stride >= 1,
                  "ego_length": self.ego_length > 0, "ego_width": self.ego_width > 0}
        for key, ok in checks.items():
            if not ok:
                raise InputError(f"model.inputs.raster.{key} is out of range: {getattr(self, key)!r}")

    @property
    def ego_channels(self) -> int:
        return self.history_frames + 1 if self.ego_history else 1

    @property
    def channel_names(self) -> tuple[str, ...]:
        agents = tuple(f"agents_t-{k}" for k in range(self.history_frames + 1))
        ego = tuple(f"ego_t-{k}" for k in range(self.ego_channels))
        return agents + ego + MAP_CHANNELS

    @property
    def num_channels(self) -> int:
        return len(self.channel_names)


def raster_config(settings: Mapping[str, Any] | None) -> RasterConfig | None:
    """``model.inputs.raster`` as a RasterConfig; None (no raster) when unset."""
    if not settings:
        return None
    known = {f.name for f in fields(RasterConfig)}
    unknown = sorted(set(settings) - known)
    if unknown:
        raise InputError(f"model.inputs.raster: unknown key(s) {', '.join(unknown)} "
                         f"(known: {', '.join(sorted(known))})")
    return RasterConfig(**settings)


@dataclass(frozen=True)
class InputSpec:
    """What the datamodule feeds and the model reads (``model.inputs``, with the radii of ``conf/features``).
    Defaults are the paper's table. ego_mode, ego_history, perturb_std, frame, ego_perturb, frame_targets, the radii
    and future_stride are the feature builder's (Table 2's ego rows, "Data.Std"; the baselines' frame, perturbation
    and per-frame targets); the model ignores them."""

    causal_len: int = 15
    causal_interval: int = 2
    future_steps: int = 15
    future_stride: int = 2  # stored frames per future step (10 Hz -> 5 Hz)
    ego_dim: int = 7
    ego_mode: str = "goal"  # goal (the paper's) | full (explicit ego features) | position (ego coordinate only)
    # | history (the ego's past poses: Vector-Chauffeur)
    perturb_std: float = 2.0
    frame: str = "goal"  # goal (x-axis towards the goal: PhysVarMix, CCIL) | ego (along the ego's heading: l5kit)
    ego_perturb: Mapping[str, Any] | None = None  # BC-perturb's pose perturbation (core.perturbation)
    ego_history: int = 0  # ego_mode history (Vector-Chauffeur): the ego's past poses in the ego vector, 5 numbers each
    lane_graph: bool = False  # the lanes' adjacency matrices (modules.batch.LANE_GRAPH_KEYS; LaneGCN)
    raster: RasterConfig | None = None  # the newest frame's BEV raster (Raster-perturb; pipelines/raster.py)
    frame_targets: bool = False  # every window frame's own future (the frame_* keys; UrbanDriver's unroll)
    num_agents: int = 30
    agent_history: int = 12
    agent_feat_dim: int = 7
    agent_radius_m: float = 50.0
    num_lanes: int = 30
    lane_points: int = 20
    lane_feat_dim: int = 10
    lane_radius_m: float = 35.0
    num_crosswalks: int = 12
    crosswalk_points: int = 13
    cross_feat_dim: int = 5
    crosswalk_radius_m: float = 35.0

    def __post_init__(self) -> None:
        if not isinstance(self.raster, RasterConfig | None):
            object.__setattr__(self, "raster", raster_config(self.raster))
        if self.frame not in FRAMES:
            raise InputError(f"model.inputs.frame must be one of {', '.join(FRAMES)}, got {self.frame!r}")
        if self.ego_mode == "history" and self.ego_history < 1:
            raise InputError(f"ego_mode history needs model.inputs.ego_history >= 1, got {self.ego_history!r}")


def input_spec(features: Mapping[str, Any], inputs: Mapping[str, Any], future_stride: int) -> InputSpec:
    """The spec of a run: ``model.inputs`` with the radii of the feature config (``conf/features``) and the
    shards' frames per future step; an error if the shards' polyline resolution differs from the model's."""
    for key in ("lane_points", "crosswalk_points"):
        if features[key] != inputs[key]:
            raise InputError(f"the shards store {features[key]} {key} per polyline but the model expects "
                             f"{inputs[key]} (model.inputs.{key})")
    radii = {key: features[key] for key in ("agent_radius_m", "lane_radius_m", "crosswalk_radius_m")}
    return InputSpec(**{**inputs, **radii, "future_stride": future_stride})

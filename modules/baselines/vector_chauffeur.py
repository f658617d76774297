"""Vector-Chauffeur (Table 1; docs/baselines.md): ChauffeurNet's training ideas (Bansal et al., 2018) on the
vectorised scene encoder. The model is BC-perturb's (the newest frame in the ego's frame -> ``SceneEncoder`` ->
its ego token -> MLP -> T x (x, y, yaw)); what ChauffeurNet adds is in the data and the loss:

- the ego's past poses as input (``model.inputs.ego_mode: history``: the ego vector holds its last
  ``ego_history`` poses in the ego frame), dropped for half the training examples (past motion dropout: the
  encoder's ego dropout zeroes the whole ego vector, ``encoder.ego_dropout: 0.5``);
- the ego-pose perturbation with the kinematic refit of the future (``model.inputs.ego_perturb``, BC-perturb's),
  with the recent past bent smoothly towards the perturbed pose (``past_blend_s``), so that the history the model
  sees leads to where it is;
- the imitation losses (waypoint and heading: l5kit's L1 in the head's units; speed: L1 of a separate speed
  read-out, as ChauffeurNet's speed output, to the target's per-step speeds) and the environment losses our batch
  supports: the geometry loss (distance of each waypoint to the target's
  path, whatever the timing) and the on-road loss (how much farther outside the lanes each waypoint is than the
  target's). ChauffeurNet's collision loss needs the other agents' future boxes, which the batch does not carry
  (docs/baselines.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from core.contract import EGO_POSE_DIM
from core.errors import InputError
from modules.baselines.bc_perturb import BCPerturb, BCPerturbModule, TrajectoryOutput
from modules.batch import PhysVarMixBatch
from modules.losses import _masked_mean
from modules.scene_encoder import MLP

DISTANCE_EPS = 1e-9  # under the square roots of distances: a finite gradient at 0
AUXILIARY = ("speed", "geometry", "onroad")  # the loss terms besides the imitation L1, weighted by loss.<name>_weight


def segment_distances(points: Tensor, start: Tensor, end: Tensor) -> Tensor:
    """[N, T, S]: the distance of every point [N, T, 2] to every segment start -> end [N, S, 2]."""
    along = end - start
    offset = points[:, :, None] - start[:, None]
    share = ((offset * along[:, None]).sum(-1) / (along.square().sum(-1)[:, None] + DISTANCE_EPS)).clamp(0.0, 1.0)
    gap = offset - share[..., None] * along[:, None]
    return (gap.square().sum(-1) + DISTANCE_EPS).sqrt()


def step_speeds(xy: Tensor, start: Tensor, step_s: float) -> Tensor:
    """[N, T]: the mean speed over each step of the positions [N, T, 2] driven from ``start`` [N, 2]."""
    path = torch.cat([start[:, None], xy], dim=1)
    return ((path[:, 1:] - path[:, :-1]).square().sum(-1) + DISTANCE_EPS).sqrt() / step_s


def speed_loss(speeds: Tensor, target: Tensor, mask: Tensor, start: Tensor, step_s: float) -> Tensor:
    """L1 (m/s) of predicted per-step speeds [N, T] to the target's (each step's displacement over ``step_s``, from
    ``start`` [N, 2]), over the steps whose both ends are valid (mask [N, T]; the start is)."""
    both = mask & torch.cat([mask.new_ones(len(mask), 1), mask[:, :-1]], dim=1)
    return _masked_mean((speeds - step_speeds(target[..., :2], start, step_s)).abs(), both)


def geometry_loss(trajectory: Tensor, target: Tensor, mask: Tensor, start: Tensor, unit: Tensor) -> Tensor:
    """Mean distance of each valid waypoint to the target's path (the polyline from ``start`` through its valid
    steps), step t's in units of ``unit[t]`` (m, [T]): ChauffeurNet's geometry loss, which follows the route's shape
    whatever the speed."""
    path = torch.cat([start[:, None], target[..., :2]], dim=1)
    distance = segment_distances(trajectory[..., :2], path[:, :-1], path[:, 1:])  # segment k ends at step k
    nearest = distance.masked_fill(~mask[:, None], torch.inf).amin(dim=-1)
    return _masked_mean(torch.where(mask, nearest, 0.0) / unit, mask)


def offroad_distances(points: Tensor, lanes: Tensor, lanes_mask: Tensor, point_mask: Tensor) -> tuple[Tensor, Tensor]:
    """(distance [N, T] of each point [N, T, 2] outside the nearest lane, rows [N] with a lane). A lane is the band
    around its centre-line segments (feature columns 0:2) of half the distance between its left and right
    boundary points (columns 2:4 and 4:6), averaged over the segment's two ends; lanes [N, P, Q, F], lanes_mask
    [N, P], point_mask [N, P, Q]. Rows without any lane segment get 0."""
    valid = point_mask & lanes_mask[..., None]
    segment = (valid[..., 1:] & valid[..., :-1]).flatten(1)  # [N, P * (Q - 1)]
    centre = lanes[..., 0:2]
    half = (lanes[..., 2:4] - lanes[..., 4:6]).norm(dim=-1) / 2
    half = ((half[..., 1:] + half[..., :-1]) / 2).flatten(1)
    distance = segment_distances(points, centre[:, :, :-1].flatten(1, 2), centre[:, :, 1:].flatten(1, 2))
    outside = (distance - half[:, None]).clamp_min(0.0).masked_fill(~segment[:, None], torch.inf).amin(dim=-1)
    has_lane = segment.any(dim=-1)
    return torch.where(has_lane[:, None], outside, 0.0), has_lane


def onroad_loss(trajectory: Tensor, target: Tensor, mask: Tensor, lanes: Tensor, lanes_mask: Tensor,
                point_mask: Tensor, unit: Tensor) -> Tensor:
    """Mean over the valid waypoints of how much farther outside the lanes each is than the target's waypoint of
    the same step (``offroad_distances``), step t's in units of ``unit[t]`` (m, [T]): our vector stand-in for
    ChauffeurNet's on-road loss, which never penalises what the expert did (a lane change, a parking manoeuvre,
    lanes beyond the 35 m radius)."""
    predicted, has_lane = offroad_distances(trajectory[..., :2], lanes, lanes_mask, point_mask)
    logged, _ = offroad_distances(target[..., :2], lanes, lanes_mask, point_mask)
    return _masked_mean((predicted - logged).clamp_min(0.0) / unit, mask & has_lane[:, None])


@dataclass
class ChauffeurOutput(TrajectoryOutput):
    """BC-perturb's output and the speed read-out."""

    speeds: Tensor  # [B, T] m/s over each step


class VectorChauffeur(BCPerturb):
    """BC-perturb's model (scene encoder -> ego token -> MLP -> the trajectory) fed the ego's past poses
    (``ego_mode: history``), and a second MLP from the ego token: the speed over each step (in units of
    ``head.speed_scale``), trained by the speed loss alone (ChauffeurNet's speed output; the plan is the poses)."""

    title = "Vector-Chauffeur"

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 head: Mapping[str, Any]) -> None:
        super().__init__(inputs, transformer, encoder, head)
        self.speed_head = MLP(self.transformer.d_model, head["hidden_dim"], self.inputs.future_steps)
        self.speed_scale = float(head["speed_scale"])
        spec = self.inputs
        if spec.ego_mode != "history" or spec.ego_dim != EGO_POSE_DIM * spec.ego_history or spec.ego_history < 1:
            raise InputError(f"Vector-Chauffeur reads the ego's past poses: model.inputs.ego_mode must be history and "
                             f"ego_dim {EGO_POSE_DIM} x ego_history, got ego_mode {spec.ego_mode!r}, ego_dim "
                             f"{spec.ego_dim}, ego_history {spec.ego_history}")

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> ChauffeurOutput:
        h = self.encode(batch, generator)
        out = self.read_out(h)
        return ChauffeurOutput(out.trajectories, out.probs, self.speed_head(h) * self.speed_scale)


class VectorChauffeurModule(BCPerturbModule):
    """Built from conf/model/vector_chauffeur.yaml as BC-perturb's module; ``loss`` adds ``step_s`` and the weights
    of the auxiliary terms (``speed_weight`` per ``head.speed_scale`` m/s; ``geometry_weight`` and
    ``onroad_weight`` per head x unit, t x ``head.xy_scale_per_step[0]`` m at step t)."""

    policy = "vector_chauffeur"
    model_class = VectorChauffeur

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 head: Mapping[str, Any], loss: Mapping[str, Any], optim: Mapping[str, Any],
                 max_nonfinite_in_a_row: int = 20) -> None:
        super().__init__(inputs, transformer, encoder, head, loss, optim, max_nonfinite_in_a_row)
        self.step_s = float(loss["step_s"])
        self.aux_weights = {name: float(loss[f"{name}_weight"]) for name in AUXILIARY}

    def _step(self, batch: PhysVarMixBatch, stage: str) -> tuple[Tensor, ChauffeurOutput]:
        """imitation (l5kit's L1 of waypoints and heading) + the weighted speed, geometry and on-road terms."""
        output = self.model(batch)
        terms = self.imitation_terms(output, batch)
        terms["imitation"] = terms.pop("loss")
        trajectory, target, mask = output.trajectories[:, 0], batch["target"], batch["target_mask"]
        start = batch["ego_state0"][:, :2]
        terms["speed"] = speed_loss(output.speeds, target, mask, start, self.step_s) / self.model.speed_scale
        unit = self.model.scale[:, 0]  # the head's x unit of each step (t x 2 m): no term outweighs the imitation's
        terms["geometry"] = geometry_loss(trajectory, target, mask, start, unit)
        terms["onroad"] = onroad_loss(trajectory, target, mask, batch["lanes"][:, -1], batch["lanes_mask"][:, -1],
                                      batch["lanes_point_mask"][:, -1], unit)
        terms["loss"] = terms["imitation"] + sum(weight * terms[name] for name, weight in self.aux_weights.items())
        self.log_terms(terms, stage, batch)
        return terms["loss"], output

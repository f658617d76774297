"""The closed-loop policies, each a ``pipelines.closed_loop.policy.Policy``:

- ``CausalWindowPolicy``: a model that plans incrementally (PhysVarMix, CCIL): its embedding cache holds the
  window's frames, each encoded once; executes its most probable trajectory with the model's kinematics.
- ``OneFramePolicy``: a model that plans from the newest frame (BC-perturb and the other baselines): one forward
  pass per plan, on the step's inputs the model asks for (the raster, the lane graph), its poses executed.
- ``LogReplayPolicy``: the oracle; replays the logged ego (0 % failures and L2 = 0 by construction).
- ``ConstantVelocityPolicy``: keeps the current speed and heading: leaves the road in any curve.

pipelines/registry.py gives a trained model the one of the first two its module's ``planning`` names.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext

import numpy as np
import torch
from torch import nn

from core.geometry import body_to_world, to_world
from modules.baselines.ccil import CCIL, CCILOutput
from modules.batch import LANE_GRAPH_KEYS, SCENE_KEYS
from modules.mixture_head import anchor_trajectory
from modules.physvarmix import PhysVarMix, PhysVarMixOutput
from pipelines.closed_loop.policy import Plan
from pipelines.closed_loop.scenes import EvalScene


class ModelPolicy:
    """What the policies of trained models share: the model in eval mode on ``device``, run under ``autocast``
    (evaluate.py: the Fabric's, so bf16-mixed evaluates in bf16), fed the step's arrays as tensors. In eval mode a
    baseline samples nothing (ego dropout and the latent noise are training's), so its plans ignore the seed."""

    deterministic = True
    scene_inputs = True

    def __init__(self, model: nn.Module, step_s: float, device: str | torch.device = "cpu",
                 autocast: Callable[[], AbstractContextManager] = nullcontext) -> None:
        self.model = model.eval()
        self.step_s = step_s
        self.device = torch.device(device)
        self.autocast = autocast
        self.like = next(model.parameters())

    def _frame(self, inputs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        keys = (*SCENE_KEYS, "ego_state0")
        return {k: torch.from_numpy(inputs[k]).to(self.device, non_blocking=True) for k in keys}


class CausalWindowPolicy(ModelPolicy):
    """Encodes every frame once (``observe`` or ``plan``) and plans from the cached causal window (PhysVarMix's
    ``new_cache`` / ``observe`` / ``step``, which CCIL shares); executes the most probable trajectory (index 0),
    with the kinematics of PhysVarMix's MPC when it is on, or of CCIL's LQR (``output_plan``)."""

    model: PhysVarMix | CCIL

    @property
    def deterministic(self) -> bool:
        """The executed trajectory is NMS's first pick: the top mode's mean with ``nms.mean_first`` (or without
        NMS, the means sorted by weight), a random draw around it otherwise (the paper's setting); a model
        without a sampler (CCIL: one trajectory) is deterministic."""
        sampler = getattr(self.model, "sampler", None)
        return sampler is None or not sampler.enabled or sampler.mean_first

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        self.cache = self.model.new_cache(len(scenes), self.like)
        self.generator = torch.Generator(self.device).manual_seed(seed)

    @torch.no_grad()
    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        with self.autocast():
            self.model.observe(self._frame(inputs), self.cache)

    @torch.no_grad()
    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        with self.autocast():
            out = self.model.step(self._frame(inputs), self.cache, self.generator)
        return output_plan(out, inputs["origin"], inputs["heading"], self.step_s)


# The step's inputs beyond the scene that ``build_step`` gives only to a model whose inputs ask for them.
ASKED_INPUTS = ("raster", *LANE_GRAPH_KEYS)


class OneFramePolicy(ModelPolicy):
    """No memory (one frame): each plan is one forward pass of the newest frame, with the step's raster or lane
    graph where the model's inputs ask for them (Raster-perturb, LaneGCN-perturb); executes its trajectory's poses
    (the simulator differentiates them into the ego's velocities). Vector-Chauffeur's past poses are in the
    frame's ego input (the simulator's scene carries the simulated ego); TD3+BC's model normalises the frame."""

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        pass

    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        pass

    def _frame(self, inputs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        asked = {k: torch.from_numpy(inputs[k]).to(self.device, non_blocking=True) for k in ASKED_INPUTS
                 if k in inputs}
        return {**super()._frame(inputs), **asked}

    @torch.no_grad()
    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        with self.autocast():
            out = self.model(self._frame(inputs))
        return trajectory_plan(out.trajectories, inputs["origin"], inputs["heading"], self.step_s)


def trajectory_plan(trajectories: torch.Tensor, origin: np.ndarray, heading: np.ndarray, step_s: float) -> Plan:
    """Trajectories [B, S, T, 3] in the sample frames (origins [B, 2], headings [B]), most probable first, as a
    world-frame Plan of the first one's poses on the step grid."""
    poses = to_world(trajectories[:, 0].float().cpu().numpy(), origin, heading)
    return Plan(step_s * np.arange(1, poses.shape[1] + 1), poses)


def output_plan(out, origin: np.ndarray, heading: np.ndarray, step_s: float) -> Plan:
    """Any model's output as a Plan: PhysVarMix's with its modes, samples and MPC kinematics, CCIL's with its LQR
    kinematics, another baseline's (``trajectories``) as its poses."""
    if isinstance(out, PhysVarMixOutput):
        return plan_from_output(out, origin, heading, step_s)
    plan = trajectory_plan(out.trajectories, origin, heading, step_s)
    if isinstance(out, CCILOutput):
        plan.kinematics = chain_kinematics(out.states.double().cpu().numpy(), heading)
    return plan


def chain_kinematics(states: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """The LQR's chain-of-integrators states [B, T, 9] (x, y, psi and their first and second derivatives in the
    sample frames of headings [B]) as a Plan's kinematics [B, T, 6]: world vx, vy, ax, ay, yaw rate, yaw
    acceleration."""
    frame = np.asarray(heading, np.float64)[:, None]
    return np.concatenate([body_to_world(states[..., 3:5], frame), body_to_world(states[..., 6:8], frame),
                           states[..., [5, 8]]], axis=-1)


def plan_from_output(out: PhysVarMixOutput, origin: np.ndarray, heading: np.ndarray, step_s: float) -> Plan:
    """The model's output (sample frames with origins [B, 2], headings [B]) as a world-frame Plan: the most
    probable trajectory (index 0, MPC-smoothed when the MPC is on), the mode means and the NMS samples."""
    plan = trajectory_plan(out.trajectories, origin, heading, step_s)
    plan.extras = {"modes": to_world(out.mixture.mu[..., :2].float().cpu().numpy(), origin, heading),
                   "mode_probs": out.mixture.pi.float().cpu().numpy(),
                   "samples": to_world(out.references[..., :2].float().cpu().numpy(), origin, heading),
                   "sample_probs": out.probs.float().cpu().numpy()}
    if out.states is not None:
        state = out.states[:, 0].double().cpu().numpy()  # x, y, psi, v_x, v_y, psi_dot, a_x, a_y, psi_ddot
        yaw = plan.poses[..., 2]
        plan.kinematics = np.concatenate([body_to_world(state[..., 3:5], yaw), body_to_world(state[..., 6:8], yaw),
                                          state[..., [5, 8]]], axis=-1)
    return plan


class LogReplayPolicy:
    """The oracle: the logged ego pose now (time 0) and of the next frames (``frame_s`` apart), as the devkit's
    ``LogFuturePlanner`` plans it. The perfect controller puts the ego on the next logged pose; the LQR controller
    tracks from the logged pose now, so it steers back towards the log instead of drifting from it."""

    deterministic = True
    scene_inputs = False

    def __init__(self, frame_s: float, horizon_frames: int = 30) -> None:
        self.frame_s, self.horizon = frame_s, horizon_frames

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        """The logged poses of every scene, padded into one array [B, F, 3] (gathered at once per plan)."""
        self.last = np.array([s.arrays.num_frames - 1 for s in scenes])
        self.log = np.zeros((len(scenes), int(self.last.max()) + 1, 3))
        for b, s in enumerate(scenes):
            self.log[b, : s.arrays.num_frames] = np.column_stack([s.arrays.ego_xy, s.arrays.ego_yaw])

    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        pass

    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        frames = np.minimum(t + np.arange(0, self.horizon + 1)[None], self.last[:, None])  # held at the scene's end
        return Plan(self.frame_s * np.arange(0, self.horizon + 1), self.log[np.arange(len(self.last))[:, None], frames])


class ConstantVelocityPolicy:
    """Straight ahead at the current speed along the current heading."""

    deterministic = True
    scene_inputs = False

    def __init__(self, step_s: float, steps: int = 15) -> None:
        self.step_s, self.steps = step_s, steps

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        pass

    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        pass

    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        x0 = torch.from_numpy(inputs["ego_state0"].astype(np.float64))  # x, y, psi, v_x (along the heading), ...
        local = anchor_trajectory(x0, self.steps, self.step_s, "constant_velocity").numpy()
        times = self.step_s * np.arange(1, self.steps + 1)
        return Plan(times, to_world(local, inputs["origin"], inputs["heading"]))

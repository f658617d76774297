"""The closed-loop policies, each a ``pipelines.closed_loop.policy.Policy``:

- ``PhysVarMixPolicy``: the model, incrementally (its embedding cache holds the window's frames).
- ``BCPerturbPolicy``: the BC-perturb baseline: one forward pass of the newest frame, its one trajectory executed.
- ``CCILPolicy``: the CCIL baseline: incrementally as PhysVarMix's, its LQR-smoothed trajectory executed.
- ``VectorChauffeurPolicy``: the Vector-Chauffeur baseline: as BC-perturb's (its past poses are in the frame's input).
- ``LaneGCNPolicy``: the LaneGCN-perturb baseline: as BC-perturb's, fed the lane graph's matrices too.
- ``RasterPerturbPolicy``: the Raster-perturb baseline: as BC-perturb's, on the raster of the simulated state.
- ``TD3BCPolicy``: the TD3+BC baseline: as BC-perturb's (its actor's trajectory executed).
- ``UrbanDriverPolicy``: the UrbanDriver baseline: as BC-perturb's (the unroll is its training only).
- ``LogReplayPolicy``: the oracle; replays the logged ego (0 % failures and L2 = 0 by construction).
- ``ConstantVelocityPolicy``: keeps the current speed and heading: leaves the road in any curve.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext

import numpy as np
import torch
from torch import nn

from core.geometry import body_to_world, to_world
from modules.baselines.bc_perturb import BCPerturb
from modules.baselines.ccil import CCIL, CCILOutput
from modules.baselines.lanegcn import LaneGCN
from modules.baselines.raster_perturb import RasterPerturb
from modules.baselines.td3_bc import TD3BC
from modules.baselines.urban_driver import UrbanDriver
from modules.baselines.vector_chauffeur import VectorChauffeur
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


class PhysVarMixPolicy(ModelPolicy):
    """Encodes every frame once (``observe`` or ``plan``) and plans from the cached causal window; executes
    the most probable trajectory (index 0), MPC-smoothed when the model's MPC is on."""

    model: PhysVarMix

    @property
    def deterministic(self) -> bool:
        """The executed trajectory is NMS's first pick: the top mode's mean with ``nms.mean_first`` (or without
        NMS, the means sorted by weight), a random draw around it otherwise (the paper's setting)."""
        sampler = self.model.sampler
        return not sampler.enabled or sampler.mean_first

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


class CCILPolicy(PhysVarMixPolicy):
    """CCIL on the same causal window and embedding cache as PhysVarMix (``CausalPlanner``); executes its one
    LQR-smoothed trajectory with the LQR's velocities and accelerations (``output_plan``)."""

    model: CCIL
    deterministic = True  # one trajectory, no sampler


class BCPerturbPolicy(ModelPolicy):
    """No memory (one frame): each plan is one forward pass of the newest frame; executes its trajectory's poses
    (the simulator differentiates them into the ego's velocities)."""

    model: BCPerturb

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        pass

    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        pass

    @torch.no_grad()
    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        with self.autocast():
            out = self.model(self._frame(inputs))
        return trajectory_plan(out.trajectories, inputs["origin"], inputs["heading"], self.step_s)


class VectorChauffeurPolicy(BCPerturbPolicy):
    """As BC-perturb's: one forward pass of the newest frame, whose ego input holds the simulated ego's past poses
    (the simulator's scene carries the simulated ego, ``build_step`` reads its history there)."""

    model: VectorChauffeur


class LaneGCNPolicy(BCPerturbPolicy):
    """As BC-perturb's, with the step's lane-graph matrices (``build_step`` gives them: the model's inputs ask)."""

    model: LaneGCN

    def _frame(self, inputs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        graph = {k: torch.from_numpy(inputs[k]).to(self.device, non_blocking=True) for k in LANE_GRAPH_KEYS}
        return {**super()._frame(inputs), **graph}


class RasterPerturbPolicy(BCPerturbPolicy):
    """As BC-perturb's: one forward pass per plan, on the raster ``build_step`` draws of the simulated state (the
    loader's rasteriser: ``pipelines.features.frame_features``)."""

    model: RasterPerturb

    def _frame(self, inputs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {**super()._frame(inputs), "raster": torch.from_numpy(inputs["raster"]).to(self.device)}


class TD3BCPolicy(BCPerturbPolicy):
    """As BC-perturb's: one forward pass of the newest frame (the model normalises it), the actor's poses
    executed."""

    model: TD3BC


class UrbanDriverPolicy(BCPerturbPolicy):
    """As BC-perturb's: one forward pass of the newest frame, its trajectory's poses executed (trained closed loop,
    it drives the same way)."""

    model: UrbanDriver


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

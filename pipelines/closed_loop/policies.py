"""The closed-loop policies, each a ``pipelines.closed_loop.policy.Policy``:

- ``PhysVarMixPolicy``: the model, incrementally (its embedding cache holds the window's frames).
- ``LogReplayPolicy``: the oracle; replays the logged ego (0 % failures and L2 = 0 by construction).
- ``ConstantVelocityPolicy``: keeps the current speed and heading: leaves the road in any curve.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext

import numpy as np
import torch

from modules.batch import SCENE_KEYS
from modules.geometry import body_to_world, to_world
from modules.mixture_head import anchor_trajectory
from modules.physvarmix import PhysVarMix, PhysVarMixOutput
from pipelines.closed_loop.policy import Plan
from pipelines.closed_loop.scenes import EvalScene


class PhysVarMixPolicy:
    """Encodes every frame once (``observe`` or ``plan``) and plans from the cached causal window; executes
    the most probable trajectory (index 0), MPC-smoothed when the model's MPC is on. ``autocast`` makes the
    context the model runs in (evaluate.py: the Fabric's, so bf16-mixed evaluates in bf16)."""

    def __init__(self, model: PhysVarMix, step_s: float, device: str | torch.device = "cpu",
                 autocast: Callable[[], AbstractContextManager] = nullcontext) -> None:
        self.model = model.eval()
        self.step_s = step_s
        self.device = torch.device(device)
        self.autocast = autocast
        self.like = next(model.parameters())

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        self.cache = self.model.new_cache(len(scenes), self.like)
        self.generator = torch.Generator(self.device).manual_seed(seed)

    def _frame(self, inputs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        keys = (*SCENE_KEYS, "ego_state0")
        return {k: torch.from_numpy(inputs[k]).to(self.device, non_blocking=True) for k in keys}

    @torch.no_grad()
    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        with self.autocast():
            self.model.observe(self._frame(inputs), self.cache)

    @torch.no_grad()
    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        with self.autocast():
            out = self.model.step(self._frame(inputs), self.cache, self.generator)
        return plan_from_output(out, inputs["origin"], inputs["heading"], self.step_s)


def plan_from_output(out: PhysVarMixOutput, origin: np.ndarray, heading: np.ndarray, step_s: float) -> Plan:
    """The model's output (sample frames with origins [B, 2], headings [B]) as a world-frame Plan: the most
    probable trajectory (index 0, MPC-smoothed when the MPC is on), the mode means and the NMS samples."""
    trajectories = out.trajectories.float().cpu().numpy()
    extras = {"modes": to_world(out.mixture.mu[..., :2].float().cpu().numpy(), origin, heading),
              "mode_probs": out.mixture.pi.float().cpu().numpy(),
              "samples": to_world(out.references[..., :2].float().cpu().numpy(), origin, heading),
              "sample_probs": out.probs.float().cpu().numpy()}
    times = step_s * np.arange(1, trajectories.shape[2] + 1)
    poses = to_world(trajectories[:, 0], origin, heading)
    kinematics = None
    if out.states is not None:
        state = out.states[:, 0].double().cpu().numpy()  # x, y, psi, v_x, v_y, psi_dot, a_x, a_y, psi_ddot
        kinematics = np.concatenate([body_to_world(state[..., 3:5], poses[..., 2]),
                                     body_to_world(state[..., 6:8], poses[..., 2]), state[..., [5, 8]]], axis=-1)
    return Plan(times, poses, extras, kinematics)


class LogReplayPolicy:
    """The oracle: the logged ego poses of the next frames (``frame_s`` apart)."""

    def __init__(self, frame_s: float, horizon_frames: int = 30) -> None:
        self.frame_s, self.horizon = frame_s, horizon_frames

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        self.scenes = scenes

    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        pass

    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        frames = t + np.arange(1, self.horizon + 1)
        poses = np.stack([np.column_stack([s.arrays.ego_xy[idx], s.arrays.ego_yaw[idx]])
                          for s in self.scenes for idx in [np.minimum(frames, s.arrays.num_frames - 1)]])
        return Plan(self.frame_s * np.arange(1, self.horizon + 1), poses)


class ConstantVelocityPolicy:
    """Straight ahead at the current speed along the current heading."""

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

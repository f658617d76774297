"""PhysVarMix on the ring road (appendix "A Simple Simulated Scenario"): the 32 agent-frame inputs through the
policy MLP as encoder, then the model's own parts from modules/: the variational mixture head over the next
`future_steps` poses, NMS sampling, the sector constraint and the MPC smoother, trained with PhysVarMixLoss.

The MPC runs at its own dt (the table's 0.1 s) on the 1 Hz references interpolated linearly: at dt = 1 s the paper's
dynamics fix the first smoothed pose from the current state alone (position and yaw lag the controls), so the
network could not steer the pose the closed loop executes. In closed loop the first pose of the most probable
smoothed trajectory is executed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from core.contract import STATE_DIM
from core.errors import InputError
from core.geometry import from_frame, to_frame, wrap_angle
from modules.losses import PhysVarMixLoss
from modules.mixture_head import VariationalMixtureHead
from modules.mpc import MPCSmoother
from modules.physics import SectorConstraint, TrajectorySampler
from modules.physvarmix import PhysVarMixOutput
from modules.ring_road.features import agent_feature_dim, agent_features
from modules.ring_road.policy import PolicyMLP, RingPolicy
from modules.ring_road.ring import DT, circle_polyline
from modules.ring_road.unroll import PoseStep


def current_state(history: Tensor) -> Tensor:
    """The MPC state x0 [B, 9] of the newest pose in its own frame: at the origin, heading 0, with the speed
    and yaw rate of the last history step; accelerations 0."""
    previous = to_frame(history[:, -2:-1], history[:, -1])[:, 0]
    zeros = torch.zeros_like(previous[:, 0])
    speed, yaw_rate = previous[:, :2].norm(dim=-1) / DT, -previous[:, 2] / DT
    return torch.stack([zeros, zeros, zeros, speed, zeros, yaw_rate, zeros, zeros, zeros], dim=-1)


class PhysVarMixRingPolicy(RingPolicy):
    def __init__(
        self,
        history_steps: int,
        future_steps: int,
        d_model: int,
        num_layers: int,
        head: Mapping[str, Any],
        nms: Mapping[str, Any],
        sector: Mapping[str, Any],
        mpc: Mapping[str, Any],
        loss: Mapping[str, Any],
        lr: float,
        weight_decay: float,
    ) -> None:
        super().__init__(lr, weight_decay)
        self.encoder = PolicyMLP(agent_feature_dim(history_steps), d_model, d_model, num_layers)
        self.head = VariationalMixtureHead(d_model, future_steps, **head)
        self.sampler = TrajectorySampler(**nms)
        self.sector = SectorConstraint(**sector)
        mpc = dict(mpc)
        self.mpc_enabled = mpc.pop("enabled", True)  # false: Table 2's "w/o MPC Smoothing" on the ring
        self.mpc = MPCSmoother(**mpc)
        self.substeps = round(DT / self.mpc.config.dt)
        if abs(self.substeps * self.mpc.config.dt - DT) > 1e-9:
            raise InputError(f"mpc.dt must divide the ring-road step of {DT} s")
        self.criterion = PhysVarMixLoss(**loss)

    def forward(
        self, history: Tensor, radius: Tensor, generator: torch.Generator | None = None, x0: Tensor | None = None
    ) -> PhysVarMixOutput:
        """Predictions in the current agent frame: S smoothed trajectories of `future_steps` poses each; from the
        MPC state ``x0`` [B, 9] in that frame (None: ``current_state``, rebuilt from the history)."""
        x0 = current_state(history) if x0 is None else x0
        lanes = None
        if self.head.anchor == "lane":  # the ring is the one lane: its centreline in the agent frame
            centre = circle_polyline(history[:, -1], radius)[:, None]
            lanes = (centre, torch.ones(centre.shape[:2], dtype=torch.bool, device=centre.device))
        mixture = self.head(self.encoder(agent_features(history, radius)), generator, x0, lanes)
        references, probs = self.sampler(mixture.mu, mixture.sigma, mixture.pi, generator)
        references = self.sector(references, x0)
        row_mask = torch.ones_like(radius, dtype=torch.bool)
        states = self.smooth(references, x0) if self.mpc_enabled else None
        return PhysVarMixOutput(mixture, references, probs, states, row_mask)

    def smooth(self, references: Tensor, x0: Tensor) -> Tensor:
        """MPC states [B, S, T, 9] at the 1 Hz steps of references [B, S, T, 3], tracked at the MPC's dt."""
        rows, samples, steps, _ = references.shape
        knots = torch.cat([x0[:, None, None, :3].expand(rows, samples, 1, 3), references], dim=2)
        delta = knots[:, :, 1:] - knots[:, :, :-1]
        delta = torch.cat([delta[..., :2], wrap_angle(delta[..., 2:])], dim=-1)
        fractions = torch.arange(1, self.substeps + 1, dtype=x0.dtype, device=x0.device) / self.substeps
        dense = knots[:, :, :-1, None] + delta[:, :, :, None] * fractions[:, None]  # [B, S, T, substeps, 3]
        states = self.mpc.smooth(dense.reshape(rows * samples, -1, 3), x0.repeat_interleave(samples, dim=0))
        return states.view(rows, samples, steps, self.substeps, STATE_DIM)[:, :, :, -1]

    def act(self, history: Tensor, radius: Tensor, generator: torch.Generator | None = None) -> Tensor:
        next_pose = self(history, radius, generator).trajectories[:, :1, 0]  # most probable one, first step
        return from_frame(next_pose, history[:, -1])[:, 0]

    def carried_state_step(self, generator: torch.Generator | None = None) -> PoseStep:
        """A closed-loop step (``unroll.PoseStep``) that carries the MPC's end state from step to step: after the
        first, each x0 is the executed smoothed state (its speed, yaw rate, accelerations and yaw acceleration; in
        its own frame, so its pose is 0) instead of ``current_state``'s rebuild from the last two history poses
        with accelerations 0. It holds that state: one per rollout. Training never carries a state (each sample
        starts from its expert history)."""
        if not self.mpc_enabled:
            raise InputError("carrying the MPC's end state needs the MPC (mpc.enabled: true)")
        carried: list[Tensor] = []

        def step(history: Tensor, radius: Tensor) -> Tensor:
            states = self(history, radius, generator, carried[-1] if carried else None).states
            executed = states[:, 0, 0]  # the most probable trajectory's first step, in the agent frame
            carried.append(torch.cat([torch.zeros_like(executed[:, :3]), executed[:, 3:]], dim=-1))
            return from_frame(executed[:, None, :3], history[:, -1])[:, 0]

        return step

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        history, future = batch["history"], batch["future"]
        output = self(history, batch["radius"])
        target_mask = torch.ones(future.shape[:2], dtype=torch.bool, device=future.device)
        terms = self.criterion(output, to_frame(future, history[:, -1]), target_mask)
        self.log_terms(terms, history.shape[0])
        return terms["loss"]

"""What a closed-loop policy is to the simulator: the ``Policy`` protocol and the ``Plan`` it returns.

Each step the simulator hands a policy the stacked ``build_step`` arrays of all scenes (numpy, one row per
scene, the step frame's ``origin`` and ``heading`` included); the policy returns a ``Plan`` in the world frame
and the simulator executes its start. A new policy or baseline implements the three methods below.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from pipelines.closed_loop.scenes import EvalScene


@dataclass
class Plan:
    """Poses [B, P, 3] (x, y, yaw, world) at ``times`` [P] seconds after the planning frame; for an MPC plan
    also its kinematics [B, P, 6] (world vx, vy, ax, ay, yaw rate, yaw acceleration), which the simulator
    executes (the MPC's controls act on the accelerations first and reach the positions steps later); and what
    the renderer draws (world frame): mode means, their weights, NMS samples and their weights."""

    times: np.ndarray
    poses: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    kinematics: np.ndarray | None = None


class Policy(Protocol):
    # True when the executed plans do not depend on reset's seed (no sampling reaches them): evaluate.py then
    # simulates one seed, since more would repeat the same rollouts.
    deterministic: bool
    # False when the policy reads only ``ego_state0``, ``origin`` and ``heading`` of the step's inputs: the simulator
    # then skips the scene features (agents, lanes, crosswalks), most of a reference policy's simulation time.
    scene_inputs: bool

    def reset(self, scenes: list[EvalScene], seed: int) -> None:
        """Start a batch of scenes (their live arrays: the other agents as the simulation moves them, the ego as
        logged until the simulation writes it); ``seed`` seeds any sampling."""
        ...

    def observe(self, inputs: dict[str, np.ndarray], t: int) -> None:
        """Frame ``t`` passes without a replan (a policy with memory records it)."""
        ...

    def plan(self, inputs: dict[str, np.ndarray], t: int) -> Plan:
        """A new plan from frame ``t``."""
        ...

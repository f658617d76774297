"""PhysVarMix: scene encoder per causal frame -> causal network -> variational mixture head -> NMS sampling ->
sector constraint -> MPC smoother. Each part is configured by the config section of the same name."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from modules.causal_network import CausalPlanner
from modules.mixture_head import MixtureOutput, VariationalMixtureHead
from modules.mpc import MPCSmoother
from modules.physics import SectorConstraint, TrajectorySampler
from modules.precision import full_precision


@dataclass
class PhysVarMixOutput:
    """Predictions for N rows (N = B, or B * L in per-position training), S trajectories each."""

    mixture: MixtureOutput
    references: Tensor  # [N, S, T, 3] sampled (or mode-mean) trajectories after the sector constraint
    probs: Tensor  # [N, S] inherited mode weights; index 0 is the most probable
    states: Tensor | None  # [N, S, T, 9] MPC-smoothed states, None without MPC
    row_mask: Tensor  # bool [N]; False for rows of padded frames

    @property
    def trajectories(self) -> Tensor:
        """The final (x, y, yaw) trajectories [N, S, T, 3]: smoothed when the MPC is on."""
        return self.references if self.states is None else self.states[..., :3]


class PhysVarMix(CausalPlanner):
    """The scene encoder, causal network and aggregation are ``CausalPlanner``'s (shared with CCIL); this adds the
    variational mixture head, NMS sampling, the sector constraint and the MPC."""

    def __init__(
        self,
        inputs: Mapping[str, Any],
        transformer: Mapping[str, Any],
        encoder: Mapping[str, Any],
        causal: Mapping[str, Any],
        head: Mapping[str, Any],
        sector: Mapping[str, Any],
        nms: Mapping[str, Any],
        mpc: Mapping[str, Any],
    ) -> None:
        super().__init__(inputs, transformer, encoder, causal)
        self.head = VariationalMixtureHead(self.transformer.d_model, self.inputs.future_steps, step_s=mpc["dt"],
                                           **head)
        self.sampler = TrajectorySampler(**nms)
        self.sector = SectorConstraint(**sector)
        mpc = dict(mpc)
        self.mpc_enabled, self.mpc_solver = mpc.pop("enabled"), mpc.pop("solver")
        self.mpc = MPCSmoother(**mpc)

    def decode(
        self, h: Tensor, x0: Tensor, row_mask: Tensor, generator: torch.Generator | None = None,
        lanes: tuple[Tensor, Tensor] | None = None,
    ) -> PhysVarMixOutput:
        """Context h [N, d], current states x0 [N, 9] -> mixture, sampled references, smoothed states. The
        head's outputs are float32; NMS, the sector and the MPC run on them with autocast off."""
        mixture = self.head(h, generator, x0, lanes)
        with full_precision(h):
            references, probs = self.sampler(mixture.mu, mixture.sigma, mixture.pi, generator)
            references = self.sector(references, x0)
            states = None
            if self.mpc_enabled:
                rows, samples, steps, _ = references.shape
                states = self.mpc.smooth(
                    references.flatten(0, 1), x0.repeat_interleave(samples, dim=0), self.mpc_solver
                )
                states = states.view(rows, samples, steps, -1)
        return PhysVarMixOutput(mixture, references, probs, states, row_mask)

"""PhysVarMix: scene encoder per causal frame -> causal network -> variational mixture head -> NMS sampling ->
sector constraint -> MPC smoother. Each part is configured by the config section of the same name."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from modules.batch import SCENE_KEYS, InputSpec, PhysVarMixBatch, select_targets
from modules.causal_network import AGGREGATIONS, CausalNetwork, SceneEmbeddingCache, mean_over_frames
from modules.mixture_head import MixtureOutput, VariationalMixtureHead
from modules.mpc import MPCSmoother
from modules.physics import SectorConstraint, TrajectorySampler
from modules.precision import full_precision
from modules.scene_encoder import SceneEncoder, TransformerSpec
from pipelines.errors import InputError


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


class PhysVarMix(nn.Module):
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
        super().__init__()
        self.inputs = InputSpec(**inputs)
        self.transformer = TransformerSpec(**transformer)
        spec = self.inputs
        self.scene_encoder = SceneEncoder.from_spec(self.transformer, spec, **encoder)
        if causal["train_aggregation"] not in AGGREGATIONS:
            raise InputError(f"causal.train_aggregation must be one of {AGGREGATIONS}, "
                             f"got {causal['train_aggregation']!r}")
        self.train_aggregation = causal["train_aggregation"]
        # "newest" (the paper: the last hidden state at inference) | "mean" (the training aggregation at
        # inference too, so the head sees in closed loop what it was trained on; docs/learning.md)
        self.eval_aggregation = causal.get("eval_aggregation", "newest")
        if self.eval_aggregation not in ("newest", "mean"):
            raise InputError(f"causal.eval_aggregation must be newest or mean, got {self.eval_aggregation!r}")
        self.causal_network = (
            CausalNetwork(self.transformer, causal["num_layers"], spec.causal_len)
            if causal["enabled"]
            else None
        )
        self.head = VariationalMixtureHead(self.transformer.d_model, spec.future_steps, step_s=mpc["dt"], **head)
        self.sampler = TrajectorySampler(**nms)
        self.sector = SectorConstraint(**sector)
        mpc = dict(mpc)
        self.mpc_enabled, self.mpc_solver = mpc.pop("enabled"), mpc.pop("solver")
        self.mpc = MPCSmoother(**mpc)

    @property
    def per_position(self) -> bool:
        """Whether this forward pass predicts for every frame of the window (training, per-position mode)."""
        return self.training and self.causal_network is not None and self.train_aggregation == "per_position"

    def encode(
        self, scene: Mapping[str, Tensor], frame_mask: Tensor, generator: torch.Generator | None = None
    ) -> Tensor:
        """Scene embeddings [B, L, d] of the window's frames, all in one encoder call; padded frames are not
        encoded and get zeros. Without the causal network only the newest frame is encoded (L = 1)."""
        if self.causal_network is None:
            scene = {key: scene[key][:, -1:] for key in SCENE_KEYS}
            frame_mask = frame_mask[:, -1:]
        batch, length = frame_mask.shape
        valid = frame_mask.flatten()
        frames = {key: scene[key].flatten(0, 1)[valid] for key in SCENE_KEYS}
        embeddings = scene["ego"].new_zeros(batch * length, self.transformer.d_model)
        # float32 whatever the autocast dtype: the causal window (and the inference cache) stay full precision
        embeddings[valid] = self.scene_encoder(**frames, generator=generator).to(embeddings.dtype)
        return embeddings.view(batch, length, -1)

    def context(self, embeddings: Tensor, frame_mask: Tensor) -> tuple[Tensor, Tensor]:
        """(h [N, d], row_mask [N]): the mean of the hidden states (training, paper), every hidden state
        (training, per-position), the newest hidden state (inference), or the newest embedding (no causal)."""
        if self.causal_network is None:
            return embeddings[:, -1], frame_mask[:, -1]
        hidden = self.causal_network(embeddings, frame_mask)
        if self.per_position:
            return hidden.flatten(0, 1), frame_mask.flatten()
        if self.training or self.eval_aggregation == "mean":
            return mean_over_frames(hidden, frame_mask), frame_mask[:, -1]
        return hidden[:, -1], frame_mask[:, -1]

    def decode(
        self, h: Tensor, x0: Tensor, row_mask: Tensor, generator: torch.Generator | None = None
    ) -> PhysVarMixOutput:
        """Context h [N, d], current states x0 [N, 9] -> mixture, sampled references, smoothed states. The
        head's outputs are float32; NMS, the sector and the MPC run on them with autocast off."""
        mixture = self.head(h, generator, x0)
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

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> PhysVarMixOutput:
        embeddings = self.encode(batch, batch["frame_mask"], generator)
        h, row_mask = self.context(embeddings, batch["frame_mask"])
        _, _, x0 = select_targets(batch, self.per_position)
        return self.decode(h, x0, row_mask, generator)

    # --- incremental inference ---------------------------------------------------------------------------
    def new_cache(self, batch_size: int, like: Tensor) -> SceneEmbeddingCache:
        """An empty embedding cache for a new scene (like: any tensor with the target dtype and device)."""
        return SceneEmbeddingCache(
            batch_size, self.transformer.d_model, self.inputs.causal_len, self.inputs.causal_interval, like
        )

    def observe(
        self, frame: Mapping[str, Tensor], cache: SceneEmbeddingCache, generator: torch.Generator | None = None
    ) -> None:
        """Encode the newest frame (scene keys with L = 1) into the cache without predicting: the frames
        between two replanning steps, and the logged history before the simulation starts."""
        ones = frame["ego"].new_ones(frame["ego"].shape[:2], dtype=torch.bool)
        cache.push(self.encode(frame, ones, generator)[:, -1])

    def step(
        self,
        frame: Mapping[str, Tensor],
        cache: SceneEmbeddingCache,
        generator: torch.Generator | None = None,
    ) -> PhysVarMixOutput:
        """One simulation step: encode only the newest frame (the scene keys with L = 1, plus ego_state0
        [B, 9]), push its embedding and predict from the cached window. Call in eval mode."""
        self.observe(frame, cache, generator)
        h, row_mask = self.context(*cache.window())
        return self.decode(h, frame["ego_state0"], row_mask, generator)

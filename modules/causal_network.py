"""Causal network: a transformer over the window of per-frame scene embeddings in which a frame attends only
to itself and earlier valid frames; the embedding cache that lets inference encode only the newest frame; and
``CausalPlanner``, what the models on a causal window share (PhysVarMix, CCIL): the scene encoder per frame, the
causal network, the aggregation of its hidden states and the incremental inference."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from core.contract import InputSpec
from core.errors import InputError
from modules.batch import SCENE_KEYS, PhysVarMixBatch, select_targets
from modules.scene_encoder import SceneEncoder, TransformerSpec

AGGREGATIONS = ("mean", "per_position")


class CausalNetwork(nn.Module):
    def __init__(self, transformer: TransformerSpec, num_layers: int, causal_len: int) -> None:
        super().__init__()
        self.num_heads = transformer.num_heads
        self.time_embed = nn.Embedding(causal_len, transformer.d_model)
        self.encoder = transformer.encoder(num_layers)

    def attention_mask(self, frame_mask: Tensor) -> Tensor:
        """bool [B * heads, L, L], True = blocked: later frames (causal) and frames before the scene start
        (padding). Every frame may attend to itself, so padded frames' rows are not fully masked (their
        outputs are finite and never used)."""
        length = frame_mask.shape[1]
        later = torch.ones(length, length, dtype=torch.bool, device=frame_mask.device).triu(1)
        blocked = later[None] | ~frame_mask[:, None, :]
        blocked &= ~torch.eye(length, dtype=torch.bool, device=frame_mask.device)
        return blocked.repeat_interleave(self.num_heads, dim=0)

    def forward(self, embeddings: Tensor, frame_mask: Tensor) -> Tensor:
        """embeddings [B, L, d] (oldest first), frame_mask [B, L] -> hidden states H [B, L, d]. The time
        embedding is indexed from the newest frame backwards, so a shorter window reuses the last entries."""
        length = embeddings.shape[1]
        x = embeddings + self.time_embed.weight[-length:]
        return self.encoder(x, mask=self.attention_mask(frame_mask))


def mean_over_frames(hidden: Tensor, frame_mask: Tensor) -> Tensor:
    """The paper's training aggregation h = mean_i H_i over each window's valid frames. [B, L, d] -> [B, d]"""
    weights = frame_mask.to(hidden.dtype)[..., None]
    return (hidden * weights).sum(dim=1) / weights.sum(dim=1).clamp_min(1.0)


class SceneEmbeddingCache:
    """Scene embeddings of the most recent frames, kept between simulation steps (one per step, 10 Hz or
    whatever the simulator runs at); `window` picks every `interval`-th, newest last, as the causal window."""

    def __init__(self, batch_size: int, d_model: int, causal_len: int, interval: int, like: Tensor) -> None:
        self.interval = interval
        capacity = (causal_len - 1) * interval + 1
        self.embeddings = like.new_zeros(batch_size, capacity, d_model)
        self.valid = torch.zeros(batch_size, capacity, dtype=torch.bool, device=like.device)

    def push(self, embedding: Tensor) -> None:
        """Append the newest frame's embedding [B, d], dropping the oldest."""
        self.embeddings = torch.cat([self.embeddings[:, 1:], embedding[:, None]], dim=1)
        self.valid = torch.cat([self.valid[:, 1:], self.valid.new_ones(self.valid.shape[0], 1)], dim=1)

    def window(self) -> tuple[Tensor, Tensor]:
        """(embeddings [B, L, d], frame_mask [B, L]) of the causal window ending at the newest frame."""
        return self.embeddings[:, :: self.interval], self.valid[:, :: self.interval]


def row_lanes(batch: Mapping[str, Tensor], per_position: bool) -> tuple[Tensor, Tensor]:
    """The lane centrelines [N, P, Q, 2] and mask [N, P] of each prediction row's frame (rows as in
    ``select_targets``): the newest frame's, or every frame's for per-position training."""
    centrelines, mask = batch["lanes"][..., 0:2], batch["lanes_mask"]
    if per_position:
        return centrelines.flatten(0, 1), mask.flatten(0, 1)
    return centrelines[:, -1], mask[:, -1]


class CausalPlanner(nn.Module):
    """Scene encoder per causal frame -> causal network -> a context h per prediction row, which a subclass
    decodes (``decode(h, x0, row_mask, generator)``): PhysVarMix's mixture head and MPC, CCIL's one trajectory and
    LQR. Built from the model config's ``inputs``, ``transformer``, ``encoder`` and ``causal`` sections."""

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 causal: Mapping[str, Any]) -> None:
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

    def decode(self, h: Tensor, x0: Tensor, row_mask: Tensor, generator: torch.Generator | None = None,
               lanes: tuple[Tensor, Tensor] | None = None) -> Any:
        """Context h [N, d], current states x0 [N, 9], row_mask [N] and the lane centrelines [N, P, Q, 2] and
        mask [N, P] of each row's frame (for a lane anchor) -> the model's output."""
        raise NotImplementedError

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> Any:
        embeddings = self.encode(batch, batch["frame_mask"], generator)
        h, row_mask = self.context(embeddings, batch["frame_mask"])
        _, _, x0 = select_targets(batch, self.per_position)
        return self.decode(h, x0, row_mask, generator, row_lanes(batch, self.per_position))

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

    def step(self, frame: Mapping[str, Tensor], cache: SceneEmbeddingCache,
             generator: torch.Generator | None = None) -> Any:
        """One simulation step: encode only the newest frame (the scene keys with L = 1, plus ego_state0
        [B, 9]), push its embedding and predict from the cached window. Call in eval mode."""
        self.observe(frame, cache, generator)
        h, row_mask = self.context(*cache.window())
        return self.decode(h, frame["ego_state0"], row_mask, generator, row_lanes(frame, per_position=False))

"""Causal network: a transformer over the window of per-frame scene embeddings in which a frame attends only
to itself and earlier valid frames; plus the embedding cache that lets inference encode only the newest
frame."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from modules.scene_encoder import TransformerSpec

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

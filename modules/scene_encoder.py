"""Scene encoder: per-entity embeddings (MLP_ego, MLP_agent, MapTransformer per lane / crosswalk polyline) and
a global transformer over [ego, agents, lanes, crosswalks]; its ego token is the frame's scene embedding."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from modules.attention import EncoderLayer, first_token

if TYPE_CHECKING:
    from core.contract import InputSpec


@dataclass(frozen=True)
class TransformerSpec:
    """The table's "General Transformer Parameters", shared by every transformer of the model."""

    d_model: int = 128
    num_heads: int = 8
    dim_feedforward: int = 128
    dropout: float = 0.1
    dropout_draws: str = "bits16"  # modules/dropout.py: "bits16" (four draws a 64-bit word) or torch's "bernoulli"

    def encoder(self, num_layers: int) -> nn.TransformerEncoder:
        """Post-norm encoder stack (MHSA, Add & Norm, ReLU FFN, Add & Norm), as in the appendix
        (``modules.attention.EncoderLayer``: nn.TransformerEncoderLayer's parameters and function)."""
        layer = EncoderLayer(self.d_model, self.num_heads, self.dim_feedforward, self.dropout, self.dropout_draws,
                             batch_first=True)
        # No nested-tensor fast path: padded rows must go through the same arithmetic in train and eval.
        return nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)


class LinearWithNorm(nn.Sequential):
    """ReLU(LayerNorm(W p + b)): the embedding of map polyline points."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.ReLU())


class MLP(nn.Sequential):
    """Linear, LayerNorm, ReLU, Linear (the appendix's MLP_ego / MLP_agent; also MLP_pi)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(
            nn.Linear(in_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim)
        )


class PolylineEncoder(nn.Module):
    """MapTransformer: embed the points, a local transformer within each polyline, max-pool valid points."""

    def __init__(self, feat_dim: int, transformer: TransformerSpec, num_layers: int) -> None:
        super().__init__()
        self.embed = LinearWithNorm(feat_dim, transformer.d_model)
        self.encoder = transformer.encoder(num_layers)

    def forward(self, polylines: Tensor, mask: Tensor, point_mask: Tensor) -> tuple[Tensor, Tensor]:
        """polylines [N, P, Q, F], mask [N, P], point_mask [N, P, Q] -> (tokens [N, P, d], valid [N, P]).

        A polyline is valid when it is and has a valid point. Invalid ones are not run (zero tokens, masked
        downstream), which also keeps attention away from fully masked rows. The first polyline always runs
        (if invalid, with its first point unmasked and its token zeroed): the encoder never gets zero rows, so
        every weight is in every step's graph, with a zero gradient when nothing is valid, and DDP needs no
        find_unused_parameters. Tokens take the encoder's dtype (bf16 / fp16 under autocast)."""
        points = point_mask & mask[..., None]
        valid = points.any(dim=-1)
        run = valid.clone()
        run.view(-1)[0] = True
        run_points = points[run]
        run_points[:, 0] |= ~valid[run]
        x = self.encoder(self.embed(polylines[run]), src_key_padding_mask=~run_points)
        pooled = x.masked_fill(~run_points[..., None], float("-inf")).amax(dim=1)
        tokens = pooled.new_zeros(*mask.shape, pooled.shape[-1])
        tokens[run] = pooled
        tokens = tokens.masked_fill(~valid[..., None], 0.0)
        return tokens, valid


class SceneEncoder(nn.Module):
    """One frame's entities -> the ego token of the global encoder. Inputs are flat over (batch x frames)."""

    def __init__(
        self,
        transformer: TransformerSpec,
        ego_dim: int,
        agent_dim: int,
        lane_feat_dim: int,
        cross_feat_dim: int,
        local_layers: int = 6,
        global_layers: int = 6,
        ego_dropout: float = 0.0,
    ) -> None:
        super().__init__()
        d = transformer.d_model
        self.ego_dropout = ego_dropout
        self.ego = MLP(ego_dim, d, d)
        self.agent = MLP(agent_dim, d, d)
        self.lane = PolylineEncoder(lane_feat_dim, transformer, local_layers)
        self.crosswalk = PolylineEncoder(cross_feat_dim, transformer, local_layers)
        self.encoder = transformer.encoder(global_layers)

    @classmethod
    def from_spec(cls, transformer: TransformerSpec, inputs: InputSpec, **encoder) -> SceneEncoder:
        """The encoder of the input widths of ``inputs`` (the model config's ``inputs``), ``encoder`` its section."""
        return cls(transformer, inputs.ego_dim, inputs.agent_history * inputs.agent_feat_dim, inputs.lane_feat_dim,
                   inputs.cross_feat_dim, **encoder)

    def _drop_ego(self, ego: Tensor, generator: torch.Generator | None) -> Tensor:
        """Ego dropout (Table 2, with explicit ego features): in training, zero a frame's ego input w.p. p."""
        if not self.training or self.ego_dropout == 0.0:
            return ego
        keep = torch.rand(ego.shape[0], 1, generator=generator, device=ego.device) >= self.ego_dropout
        return ego * keep

    def forward(
        self,
        ego: Tensor,
        agents: Tensor,
        agents_mask: Tensor,
        lanes: Tensor,
        lanes_mask: Tensor,
        lanes_point_mask: Tensor,
        crosswalks: Tensor,
        crosswalks_mask: Tensor,
        crosswalks_point_mask: Tensor,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Shapes as in modules/batch.py without the frame axis (N = batch x frames) -> [N, d_model]."""
        lane_tokens, lane_valid = self.lane(lanes, lanes_mask, lanes_point_mask)
        cross_tokens, cross_valid = self.crosswalk(crosswalks, crosswalks_mask, crosswalks_point_mask)
        ego_token = self.ego(self._drop_ego(ego, generator))[:, None]
        agent_tokens = self.agent(agents.flatten(-2))  # the 12 x 7 history flattened into MLP_agent
        tokens = torch.cat([ego_token, agent_tokens, lane_tokens, cross_tokens], dim=1)
        ego_valid = agents_mask.new_ones(ego.shape[0], 1)
        valid = torch.cat([ego_valid, agents_mask, lane_valid, cross_valid], dim=1)
        # The ego token is always a valid key, so no attention row is fully masked.
        return first_token(self.encoder, tokens, ~valid)

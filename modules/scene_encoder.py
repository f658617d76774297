"""Scene encoder: per-entity embeddings (MLP_ego, MLP_agent, MapTransformer per lane / crosswalk polyline) and
a global transformer over [ego, agents, lanes, crosswalks]; its ego token is the frame's scene embedding."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from modules.batch import EGO_GOAL_DIM


@dataclass(frozen=True)
class TransformerSpec:
    """The table's "General Transformer Parameters", shared by every transformer of the model."""

    d_model: int = 128
    num_heads: int = 8
    dim_feedforward: int = 128
    dropout: float = 0.1

    def encoder(self, num_layers: int) -> nn.TransformerEncoder:
        """Post-norm encoder stack (MHSA, Add & Norm, ReLU FFN, Add & Norm), as in the appendix."""
        layer = nn.TransformerEncoderLayer(
            self.d_model, self.num_heads, self.dim_feedforward, self.dropout, batch_first=True
        )
        # No nested-tensor fast path: padded rows must go through the same arithmetic in train and eval.
        return nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)


class LinearWithNorm(nn.Sequential):
    """ReLU(LayerNorm(W p + b)): the embedding of map polyline points."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.ReLU())


class MLP(nn.Sequential):
    """Linear, LayerNorm, ReLU, Linear (the appendix's MLP_ego / MLP_agent; also MLP_pi)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim))


class PolylineEncoder(nn.Module):
    """MapTransformer: embed the points, run a local transformer within each polyline, max-pool valid points."""

    def __init__(self, feat_dim: int, transformer: TransformerSpec, num_layers: int) -> None:
        super().__init__()
        self.embed = LinearWithNorm(feat_dim, transformer.d_model)
        self.encoder = transformer.encoder(num_layers)

    def forward(self, points: Tensor, point_mask: Tensor) -> Tensor:
        """points [N, Q, F], point_mask [N, Q] -> [N, d]; polylines without a valid point give zeros (they are
        masked downstream), and are not run at all, which also keeps attention away from all-masked rows."""
        has_points = point_mask.any(dim=-1)
        out = points.new_zeros(points.shape[0], self.embed[0].out_features)
        if has_points.any():
            mask = point_mask[has_points]
            x = self.encoder(self.embed(points[has_points]), src_key_padding_mask=~mask)
            out[has_points] = x.masked_fill(~mask[..., None], float("-inf")).amax(dim=1)
        return out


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

    def _drop_ego(self, ego: Tensor, generator: torch.Generator | None) -> Tensor:
        """Ego dropout (Table 2): in training, zero a sample's own ego features (never the goal) w.p. p."""
        if not self.training or self.ego_dropout == 0.0:
            return ego
        keep = torch.rand(ego.shape[0], 1, generator=generator, device=ego.device) >= self.ego_dropout
        own = ego[:, EGO_GOAL_DIM:] * keep
        return torch.cat([ego[:, :EGO_GOAL_DIM], own], dim=-1)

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
        n = ego.shape[0]
        lane_points = lanes_point_mask & lanes_mask[..., None]
        cross_points = crosswalks_point_mask & crosswalks_mask[..., None]
        tokens = torch.cat(
            [
                self.ego(self._drop_ego(ego, generator))[:, None],
                self.agent(agents.flatten(-2)),  # the 12 x 7 history flattened into MLP_agent
                self.lane(lanes.flatten(0, 1), lane_points.flatten(0, 1)).view(n, lanes.shape[1], -1),
                self.crosswalk(crosswalks.flatten(0, 1), cross_points.flatten(0, 1)).view(n, crosswalks.shape[1], -1),
            ],
            dim=1,
        )
        valid = torch.cat(
            [ego.new_ones(n, 1, dtype=torch.bool), agents_mask, lane_points.any(-1), cross_points.any(-1)], dim=1
        )
        # The ego token is always a valid key, so no attention row is fully masked.
        return self.encoder(tokens, src_key_padding_mask=~valid)[:, 0]

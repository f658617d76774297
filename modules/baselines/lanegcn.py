"""LaneGCN-perturb (Table 1, nuPlan; docs/baselines.md): LaneGCN's networks (Liang et al., 2020) predicting the
ego's trajectory, trained with BC-perturb's ego perturbation (the datamodule's ``model.inputs.ego_perturb``).

- MapNet: the centre line of every selected lane cut into segments (lane nodes); a node's features from its
  centre and direction (and the lane's light one-hot); ``local_layers`` residual LaneConv blocks,
  Y = X W0 + sum_r A_r X W_r over the predecessor / successor relations at dilations k (the k-th power of the node
  adjacency) and the left / right neighbours (``LaneGraph``).
- ActorNet: 1D convolutions in three groups with a feature pyramid over each actor's past displacements and
  validity; the ego's past poses are an actor too (``model.inputs.ego_mode: history``).
- FusionNet: actor-to-lane, lane-to-lane (LaneConv blocks), lane-to-actor, actor-to-actor attention, each key
  within a distance of its query.
- Head: the ego actor's feature -> MLP -> T x (x, y, yaw), scaled per step and trained with BC-perturb's L1
  (``BCPerturbModule``: the module, the loss and the policy are BC-perturb's).

Widths and depths come from the shared sections: ``transformer`` (d_model: every feature width; num_heads,
dim_feedforward, dropout: the fusion's attention) and ``encoder`` (local_layers: MapNet's LaneConv blocks,
global_layers: attention layers per fusion stage, plus LaneGCN's own keys), so ``size=sample_cpu`` sizes it too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from core.contract import InputSpec
from core.errors import InputError
from modules.baselines.bc_perturb import BCPerturb, BCPerturbModule, TrajectoryOutput, step_scale
from modules.batch import LANE_GRAPH_KEYS, SCENE_KEYS, PhysVarMixBatch
from modules.scene_encoder import MLP, TransformerSpec

LIGHT_CHANNELS = slice(6, 10)  # the lanes feature's light one-hot (pipelines/features.py)
POSE_DIM = 5  # ego_mode history: x, y, cos yaw, sin yaw, 1 per pose
ZERO_BLOCK = 5  # LaneGraph's table: blocks X, L_suc X, L_suc^2 X, L_pre X, L_pre^2 X, then a zero lane


class LaneGraph:
    """The node-level relations of one batch's lane nodes [B, P, S] (S segments per lane), each relation's sum
    ``relation(X)[b, p, s] = sum_j A_r[(p, s), j] X[b, j]`` gathered as one row of a table, at the valid nodes only:
    no [PS, PS] matrices, and no work on the padded nodes (a quarter on the nuPlan sample), whose outputs the blocks
    zero anyway.

    Successor: along a lane node s -> s + 1; the last node of lane p -> the first node of each successor lane of p.
    Node paths of k hops then run through at most two lane links for k < 2S, so the k-th power's (binary)
    successors of (p, s) sit at position s + k of the sequence [X_p, (L X)_p, (L^2 X)_p] (L the lane successor
    matrix, L^2 binarised). Predecessor: the same on the lanes reversed with the predecessor matrix. Left / right:
    the node of the neighbour lane nearest to the node's centre (at most one neighbour lane each side; the first
    if a row held more). The table is ``lanes`` X per sample, one product: blocks X, L_suc X, L_suc^2 X, L_pre X,
    L_pre^2 X (P lanes each) and a zero lane (a node without a neighbour); ``index`` [V, R] holds each valid
    node's row of it per relation, in ``names()`` order."""

    def __init__(self, adjacency: Mapping[str, Tensor], centres: Tensor, node_mask: Tensor,
                 dilations: Sequence[int]) -> None:
        b, p, s, _ = centres.shape
        if max(dilations) >= 2 * s:
            raise InputError(f"LaneConv dilations must stay below twice the segments per lane ({2 * s}), "
                             f"got {max(dilations)}")
        self.dilations, self.node_mask = tuple(dilations), node_mask
        lane = {key: adjacency[key].to(centres.dtype) for key in LANE_GRAPH_KEYS}
        suc, pre = lane["lane_successor"], lane["lane_predecessor"]
        eye = torch.eye(p, dtype=centres.dtype, device=centres.device).expand(b, p, p)
        self.lanes = torch.cat([eye, suc, (suc @ suc).clamp(max=1.0), pre, (pre @ pre).clamp(max=1.0),
                                suc.new_zeros(b, 1, p)], dim=1)  # [B, 5P + 1, P]: the blocks' lane matrices
        self.valid = node_mask.reshape(-1).nonzero().squeeze(1)  # flat (b, p, s) of the valid nodes [V]
        device = centres.device
        sample = torch.arange(b, device=device)[:, None, None, None]

        def row(block: Tensor | int, lane: Tensor | int, position: Tensor | int) -> Tensor:
            """The table row of (sample, block, lane, position), broadcast to [B, P, S, *]."""
            return (sample * (5 * p + 1) + block * p + lane) * s + position

        lanes, along = torch.arange(p, device=device)[:, None, None], torch.arange(s, device=device)
        chains = []
        for blocks, reverse in (((0, 3, 4), True), ((0, 1, 2), False)):  # pre, suc: the blocks 0, 1, 2 links away
            position = (s - 1 - along if reverse else along)[:, None] + torch.tensor(self.dilations, device=device)
            hop, at = position // s, position % s  # [S, K]: lane links crossed, node position on that lane
            chains.append(row(torch.tensor(blocks, device=device)[hop], lanes, s - 1 - at if reverse else at))
        sides = []
        for key in ("lane_left", "lane_right"):
            has, other, nearest = self._nearest(lane[key], centres)
            sides.append(torch.where(has[..., None, None], row(0, other[..., None, None], nearest[..., None]),
                                     row(ZERO_BLOCK, 0, 0)))
        self.index = torch.cat([*chains, *sides], dim=-1).reshape(b * p * s, len(self.names())).index_select(
            0, self.valid)

    @staticmethod
    def _nearest(matrix: Tensor, centres: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(has-neighbour [B, P], the neighbour lane [B, P], each node's nearest node on it [B, P, S])."""
        b, p, s, _ = centres.shape
        has, lane = matrix.max(dim=-1)  # the first linked lane of each row
        theirs = centres.gather(1, lane[:, :, None, None].expand(b, p, s, 2))  # [B, P, S(t), 2]
        return has > 0, lane, torch.cdist(centres, theirs).argmin(dim=-1)

    def names(self) -> list[str]:
        return [f"{kind}{k}" for kind in ("pre", "suc") for k in self.dilations] + ["left", "right"]

    def gather(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Node features x [B, P, S, d] -> (x at the valid nodes [V, d], every relation's sum there, side by side
        in ``names()`` order [V, R x d])."""
        b, p, s, d = x.shape
        x = (x * self.node_mask[..., None]).reshape(b, p, s * d)
        table = (self.lanes @ x).reshape(-1, d)
        return (x.reshape(-1, d).index_select(0, self.valid),
                table.index_select(0, self.index.reshape(-1)).view(len(self.valid), self.index.shape[1] * d))

    def scatter(self, y: Tensor) -> Tensor:
        """Features at the valid nodes [V, d] -> [B, P, S, d], zero at the others."""
        return y.new_zeros(self.node_mask.numel(), y.shape[-1]).index_copy(0, self.valid, y).view(
            *self.node_mask.shape, -1)


class LaneConv(nn.Module):
    """Y = X W0 + sum_r A_r X W_r (no biases): one weight matrix per relation of the ``LaneGraph``."""

    def __init__(self, width: int, relations: int) -> None:
        super().__init__()
        self.center = nn.Linear(width, width, bias=False)
        self.relations = nn.Linear(width * relations, width, bias=False)  # [W_1; ...; W_R] stacked

    def forward(self, own: Tensor, relations: Tensor) -> Tensor:
        """``LaneGraph.gather``'s pair -> Y at the valid nodes [V, d]."""
        return self.center(own) + self.relations(relations)


class LaneConvBlock(nn.Module):
    """LaneGCN's residual block: LaneConv, norm, ReLU, linear, norm, + input, ReLU; zero at the padded nodes."""

    def __init__(self, width: int, relations: int) -> None:
        super().__init__()
        self.conv = LaneConv(width, relations)
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.linear = nn.Linear(width, width)

    def forward(self, x: Tensor, graph: LaneGraph) -> Tensor:
        own, relations = graph.gather(x)
        y = self.norm2(self.linear(F.relu(self.norm1(self.conv(own, relations)))))
        return graph.scatter(F.relu(y + own))


def conv_norm(x: Tensor, conv: nn.Conv1d, norm: nn.GroupNorm) -> Tensor:
    """``norm(conv(x))`` (no bias; one group: the norm over every step and channel) on x [N, T, C_in] with the
    channels last -> [N, T', C_out]: the convolution as one matmul over the kernel's shifted steps side by side,
    the norm as a layer norm over (T', C_out). The same values in under half the time on ActorNet's few steps
    (T <= 6), where mkldnn's convolution and the group norm's backward are slow."""
    k, stride, pad = conv.kernel_size[0], conv.stride[0], conv.padding[0]
    padded = F.pad(x, (0, 0, pad, pad))
    last = padded.shape[1] - k  # the last window's first step
    shifted = torch.cat([padded[:, i: i + last + 1: stride] for i in range(k)], dim=-1)  # [N, T', k x C_in]
    y = shifted @ conv.weight.permute(2, 1, 0).reshape(-1, conv.out_channels)
    return F.layer_norm(y, y.shape[1:], eps=norm.eps) * norm.weight + norm.bias


class Res1d(nn.Module):
    """Two 1D convolutions (kernel 3) with group norms, and a 1x1 projection of the input when the shape changes;
    channels last (``conv_norm``)."""

    def __init__(self, n_in: int, n_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(n_in, n_out, 3, stride, 1, bias=False)
        self.conv2 = nn.Conv1d(n_out, n_out, 3, 1, 1, bias=False)
        self.norm1, self.norm2 = nn.GroupNorm(1, n_out), nn.GroupNorm(1, n_out)
        self.skip = (nn.Sequential(nn.Conv1d(n_in, n_out, 1, stride, bias=False), nn.GroupNorm(1, n_out))
                     if stride != 1 or n_in != n_out else nn.Identity())

    def forward(self, x: Tensor) -> Tensor:
        """x [N, T, n_in] -> [N, T / stride, n_out]."""
        y = conv_norm(F.relu(conv_norm(x, self.conv1, self.norm1)), self.conv2, self.norm2)
        return F.relu(y + (x if isinstance(self.skip, nn.Identity) else conv_norm(x, *self.skip)))


class ActorNet(nn.Module):
    """Three groups of two residual 1D blocks (widths d/4, d/2, d; the later groups halve the time axis), lateral
    convolutions into d summed top-down (the feature pyramid), one more block; the newest step's feature."""

    def __init__(self, width: int, n_in: int = 3) -> None:
        super().__init__()
        widths = [max(width // 4, 1), max(width // 2, 1), width]
        self.groups = nn.ModuleList()
        for i, w in enumerate(widths):
            first = Res1d(n_in if i == 0 else widths[i - 1], w, stride=1 if i == 0 else 2)
            self.groups.append(nn.Sequential(first, Res1d(w, w)))
        self.lateral = nn.ModuleList(nn.Sequential(nn.Conv1d(w, width, 3, 1, 1, bias=False), nn.GroupNorm(1, width))
                                     for w in widths)
        self.output = Res1d(width, width)

    def forward(self, x: Tensor) -> Tensor:
        """x [N, T, n_in] (channels last) -> [N, width]."""
        levels = []
        for group in self.groups:
            x = group(x)
            levels.append(x)
        out = conv_norm(levels[-1], *self.lateral[-1])
        for level, lateral in zip(levels[-2::-1], list(self.lateral)[-2::-1], strict=True):
            up = F.interpolate(out.transpose(1, 2), size=level.shape[1], mode="linear", align_corners=False)
            out = up.transpose(1, 2) + conv_norm(level, *lateral)
        return self.output(out)[:, -1]


class DistanceAttention(nn.Module):
    """Post-norm cross-attention and feed-forward, each query attending to the valid keys within ``radius`` metres
    (and to a learned null key, so a query with none keeps its feature)."""

    def __init__(self, spec: TransformerSpec, radius: float) -> None:
        super().__init__()
        d = spec.d_model
        self.radius = radius
        self.attention = nn.MultiheadAttention(d, spec.num_heads, dropout=spec.dropout, batch_first=True)
        self.null = nn.Parameter(torch.zeros(1, 1, d))
        self.feed_forward = nn.Sequential(nn.Linear(d, spec.dim_feedforward), nn.ReLU(), nn.Dropout(spec.dropout),
                                          nn.Linear(spec.dim_feedforward, d))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout = nn.Dropout(spec.dropout)

    def forward(self, query: Tensor, query_xy: Tensor, keys: Tensor, keys_xy: Tensor, keys_mask: Tensor) -> Tensor:
        """query [B, Nq, d] at [B, Nq, 2]; keys [B, Nk, d] at [B, Nk, 2], valid where keys_mask [B, Nk]."""
        b, nq = query.shape[:2]
        near = (torch.cdist(query_xy, keys_xy) <= self.radius) & keys_mask[:, None]
        allowed = torch.cat([near.new_ones(b, nq, 1), near], dim=-1)
        keys = torch.cat([self.null.expand(b, 1, -1).to(keys.dtype), keys], dim=1)
        blocked = ~allowed.repeat_interleave(self.attention.num_heads, dim=0)
        attended, _ = self.attention(query, keys, keys, attn_mask=blocked, need_weights=False)
        x = self.norm1(query + self.dropout(attended))
        return self.norm2(x + self.dropout(self.feed_forward(x)))


class LaneGCN(nn.Module):
    """MapNet, ActorNet, FusionNet (A2L, L2L, L2A, A2A) and the ego's read-out."""

    title: ClassVar[str] = "LaneGCN-perturb"

    def __init__(self, inputs: Mapping[str, Any], transformer: Mapping[str, Any], encoder: Mapping[str, Any],
                 head: Mapping[str, Any]) -> None:
        super().__init__()
        self.inputs = InputSpec(**inputs)
        self._check_inputs()
        spec = TransformerSpec(**transformer)
        d = spec.d_model
        self.dilations = tuple(int(k) for k in encoder["dilations"])
        relations = 2 * len(self.dilations) + 2
        self.history = self.inputs.ego_history
        self.node_centre = nn.Sequential(nn.Linear(2, d), nn.ReLU(), nn.Linear(d, d), nn.LayerNorm(d))
        self.node_segment = nn.Sequential(nn.Linear(2 + 4, d), nn.ReLU(), nn.Linear(d, d), nn.LayerNorm(d))
        self.map_net = nn.ModuleList(LaneConvBlock(d, relations) for _ in range(encoder["local_layers"]))
        self.actor_net = ActorNet(d)
        self.actor_position = nn.Sequential(nn.Linear(2, d), nn.ReLU(), nn.Linear(d, d), nn.LayerNorm(d))
        radius = encoder["radius_m"]
        self.actor_to_lane = nn.ModuleList(DistanceAttention(spec, radius["actor_to_lane"])
                                           for _ in range(encoder["global_layers"]))
        self.lane_to_lane = nn.ModuleList(LaneConvBlock(d, relations) for _ in range(encoder["fusion_lane_layers"]))
        self.lane_to_actor = nn.ModuleList(DistanceAttention(spec, radius["lane_to_actor"])
                                           for _ in range(encoder["global_layers"]))
        self.actor_to_actor = nn.ModuleList(DistanceAttention(spec, radius["actor_to_actor"])
                                            for _ in range(encoder["global_layers"]))
        steps = self.inputs.future_steps
        self.head = MLP(d, head["hidden_dim"], steps * 3)
        self.register_buffer("scale", step_scale(steps, head["xy_scale_per_step"]), persistent=False)

    def _check_inputs(self) -> None:
        spec = self.inputs
        problems = []
        if spec.causal_len != 1:
            problems.append(f"model.inputs.causal_len must be 1, got {spec.causal_len}")
        if not spec.lane_graph:
            problems.append("model.inputs.lane_graph must be true (LaneConv needs the lane graph)")
        if spec.ego_mode != "history" or spec.ego_history < 2 or spec.ego_dim != POSE_DIM * spec.ego_history:
            problems.append("the ego is an actor: model.inputs.ego_mode must be history with ego_history >= 2 and "
                            f"ego_dim = {POSE_DIM} x ego_history")
        if spec.agent_history < 2 * spec.ego_history - 1:
            problems.append(f"model.inputs.agent_history must be at least 2 x ego_history - 1 "
                            f"({2 * spec.ego_history - 1}): agents are read at the ego history's 0.2 s steps")
        if problems:
            raise InputError(f"{self.title}: " + "; ".join(problems))

    def forward(self, batch: PhysVarMixBatch, generator: torch.Generator | None = None) -> TrajectoryOutput:
        frame = {key: batch[key][:, -1] for key in (*SCENE_KEYS, *LANE_GRAPH_KEYS)}
        return self.read_out(self.encode(frame))

    def encode(self, frame: Mapping[str, Tensor]) -> Tensor:
        """One frame's scene (keys [B, ...]) -> the ego actor's feature [B, d]."""
        nodes, node_xy, node_mask, graph = self.map_features(frame)
        actors, actor_xy, actor_mask = self.actor_features(frame)
        b, p, s, d = nodes.shape
        for layer in self.actor_to_lane:
            nodes = layer(nodes.reshape(b, p * s, d), node_xy.reshape(b, p * s, 2), actors, actor_xy,
                          actor_mask).view(b, p, s, d) * node_mask[..., None]
        for block in self.lane_to_lane:
            nodes = block(nodes, graph)
        flat, flat_xy, flat_mask = nodes.reshape(b, p * s, d), node_xy.reshape(b, p * s, 2), node_mask.reshape(b, -1)
        for layer in self.lane_to_actor:
            actors = layer(actors, actor_xy, flat, flat_xy, flat_mask)
        for layer in self.actor_to_actor:
            actors = layer(actors, actor_xy, actors, actor_xy, actor_mask)
        return actors[:, 0]

    def map_features(self, frame: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, LaneGraph]:
        """MapNet: lane nodes [B, P, S, d], their centres [B, P, S, 2], validity [B, P, S] and the graph."""
        lanes = frame["lanes"]
        points = lanes[..., 0:2]
        centres = (points[:, :, 1:] + points[:, :, :-1]) / 2
        direction = points[:, :, 1:] - points[:, :, :-1]
        light = lanes[:, :, 1:, LIGHT_CHANNELS]
        point_mask = frame["lanes_point_mask"]
        node_mask = frame["lanes_mask"][:, :, None] & point_mask[:, :, 1:] & point_mask[:, :, :-1]
        graph = LaneGraph(frame, centres, node_mask, self.dilations)
        x = F.relu(self.node_centre(centres) + self.node_segment(torch.cat([direction, light], dim=-1)))
        x = x * node_mask[..., None]
        for block in self.map_net:
            x = block(x, graph)
        return x, centres, node_mask, graph

    def actor_features(self, frame: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """ActorNet on the ego (actor 0) and the agents at the ego history's steps: features [B, 1 + A, d], current
        positions [B, 1 + A, 2] and validity [B, 1 + A]."""
        b, t = frame["ego"].shape[0], self.history
        ego = frame["ego"].view(b, t, POSE_DIM).flip(1)  # oldest first
        newest = frame["agents"].shape[2] - 1  # the agents' 10 Hz frames at the ego history's 0.2 s steps
        steps = torch.arange(newest - 2 * (t - 1), newest + 1, 2, device=frame["agents"].device)
        agents = frame["agents"].index_select(2, steps)  # oldest first
        xy = torch.cat([ego[:, None, :, 0:2], agents[..., 0:2]], dim=1)  # [B, 1 + A, T, 2]
        seen = torch.cat([ego[:, None, :, 4] > 0, agents[..., 6] > 0], dim=1)
        both = seen[..., 1:] & seen[..., :-1]
        step = torch.cat([xy.new_zeros(*xy.shape[:2], 1, 2), (xy[:, :, 1:] - xy[:, :, :-1]) * both[..., None]], dim=2)
        history = torch.cat([step, seen[..., None].to(xy.dtype)], dim=-1)  # [B, N, T, 3]: dx, dy, valid
        mask = torch.cat([seen.new_ones(b, 1), frame["agents_mask"]], dim=1)
        valid = mask.reshape(-1).nonzero().squeeze(1)  # ActorNet on the valid actors only (a third are padding)
        features = self.actor_net(history.reshape(-1, t, 3).index_select(0, valid))
        features = features.new_zeros(mask.numel(), features.shape[-1]).index_copy(0, valid, features)
        now = xy[:, :, -1]
        return (features.view(*mask.shape, -1) + self.actor_position(now)) * mask[..., None], now, mask

    read_out = BCPerturb.read_out  # ego features [B, d] -> one trajectory each, scaled per step (head, scale)


class LaneGCNModule(BCPerturbModule):
    """BC-perturb's module (loss, optimiser, validation) on the LaneGCN model; conf/model/lanegcn_perturb.yaml."""

    policy = "lanegcn_perturb"
    model_class: ClassVar[type[nn.Module]] = LaneGCN

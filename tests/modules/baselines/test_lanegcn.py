"""LaneGCN-perturb: the LaneConv against a numpy transcription of Y = X W0 + sum_r A_r X W_r (the node adjacency
built explicitly, its dilations as matrix powers); the LaneConv block (computed at the valid nodes only) and
ActorNet (channels last) against the full-layout forms they replace, outputs and gradients on random batches;
trained a few steps on both samples, its checkpoint evaluated closed and open loop through evaluate(); Table 1's
parameter count; the sample_cpu config."""

from __future__ import annotations

from pathlib import Path

import baseline_checks as checks
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hydra.utils import instantiate
from train_helpers import TINY_BASELINES

from core.config import compose_config
from core.errors import InputError
from modules.baselines.lanegcn import ActorNet, LaneConv, LaneConvBlock, LaneGCN, LaneGCNModule, LaneGraph
from modules.batch import LANE_GRAPH_KEYS

pytestmark = pytest.mark.usefixtures("one_torch_thread")

S = 4  # segments per lane
DILATIONS = (1, 2, 4, 7)


def tiny_graph() -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Lanes 0 -> {1, 3}, 1 -> 2, 3 -> 2 (two 2-lane paths from 0 to 2); 3 lies left of 1 (same x range), and 1
    right of 3. Returns the lane matrices and the segment centres [P, S, 2]."""
    successor = np.zeros((4, 4))
    successor[0, 1] = successor[0, 3] = successor[1, 2] = successor[3, 2] = 1
    left, right = np.zeros((4, 4)), np.zeros((4, 4))
    left[1, 3] = right[3, 1] = 1
    x = np.arange(S) + 0.5
    centres = np.stack([np.column_stack([x - S, np.zeros(S)]), np.column_stack([x, np.zeros(S)]),
                        np.column_stack([x + S, np.zeros(S)]), np.column_stack([x + 0.2, np.full(S, 3.5)])])
    return {"lane_successor": successor, "lane_predecessor": successor.T.copy(), "lane_left": left,
            "lane_right": right}, centres


def node_matrices(lanes: dict[str, np.ndarray], centres: np.ndarray) -> dict[str, np.ndarray]:
    """The node-level relations written out: A_suc (along a lane, then last node -> successor lanes' first nodes),
    A_pre (the reverse rule with the predecessor matrix), their k-th powers made binary; left / right: each node
    -> the nearest node of its neighbour lane."""
    p = len(centres)
    n = p * S

    def chain(matrix: np.ndarray, forward: bool) -> np.ndarray:
        a = np.zeros((n, n))
        for lane in range(p):
            for s in range(S):
                i = lane * S + s
                inner = s + 1 if forward else s - 1
                if 0 <= inner < S:
                    a[i, lane * S + inner] = 1
                else:
                    for other in np.flatnonzero(matrix[lane]):
                        a[i, other * S + (0 if forward else S - 1)] = 1
        return a

    out = {}
    for name, matrix, forward in (("pre", lanes["lane_predecessor"], False), ("suc", lanes["lane_successor"], True)):
        a = chain(matrix, forward)
        for k in DILATIONS:
            out[f"{name}{k}"] = (np.linalg.matrix_power(a, k) > 0).astype(float)
    for name in ("left", "right"):
        a = np.zeros((n, n))
        for lane, other in zip(*np.nonzero(lanes[f"lane_{name}"]), strict=True):
            for s in range(S):
                t = np.argmin(np.linalg.norm(centres[other] - centres[lane, s], axis=1))
                a[lane * S + s, other * S + t] = 1
        out[name] = a
    return out


def test_laneconv_is_the_sum_over_the_relations_adjacency():
    lanes, centres = tiny_graph()
    torch.manual_seed(0)
    d = 3
    graph = LaneGraph({k: torch.tensor(v, dtype=torch.float32)[None] for k, v in lanes.items()},
                      torch.tensor(centres, dtype=torch.float32)[None], torch.ones(1, 4, S, dtype=torch.bool),
                      DILATIONS)
    conv = LaneConv(d, len(graph.names()))
    x = torch.randn(1, 4, S, d)
    got = conv(*graph.gather(x)).detach().numpy()  # every node valid: [P x S, d] in node order
    matrices = node_matrices(lanes, centres)
    assert set(matrices) == set(graph.names())
    xs = x[0].numpy().reshape(-1, d).astype(np.float64)
    w0 = conv.center.weight.detach().numpy().astype(np.float64)
    w = conv.relations.weight.detach().numpy().astype(np.float64)
    want = xs @ w0.T
    for r, name in enumerate(graph.names()):
        want += matrices[name] @ xs @ w[:, r * d:(r + 1) * d].T
    np.testing.assert_allclose(got, want, atol=1e-5)
    # 7 hops from lane 0's first node: 3 along it, 1 into lanes 1 and 3, 3 along them
    assert np.flatnonzero(matrices["suc7"][0]).tolist() == [1 * S + 3, 3 * S + 3]


def random_graphs(batch: int, lanes: int, seed: int) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """A batch of random lane graphs as the datamodule feeds them (successors, their transpose as predecessors, at
    most one left / right neighbour per lane), random segment centres [B, P, S, 2] and a node mask with padded
    lanes and padded points (a missing point drops both its segments)."""
    g = np.random.default_rng(seed)
    successor = (g.random((batch, lanes, lanes)) < 0.25) & ~np.eye(lanes, dtype=bool)
    sides = np.zeros((2, batch, lanes, lanes), bool)
    side, rows, cols = np.nonzero(g.random((2, batch, lanes)) < 0.5)
    sides[side, rows, cols, g.integers(0, lanes, len(rows))] = True
    matrices = {"lane_successor": successor, "lane_predecessor": successor.transpose(0, 2, 1), "lane_left": sides[0],
                "lane_right": sides[1]}
    points = g.random((batch, lanes, S + 1)) > 0.1
    node_mask = (g.random((batch, lanes, 1)) > 0.3) & points[:, :, 1:] & points[:, :, :-1]
    return ({k: torch.tensor(v) for k, v in matrices.items()}, torch.tensor(g.normal(size=(batch, lanes, S, 2)) * 3),
            torch.tensor(node_mask))


def full_layout_block(block: LaneConvBlock, x: torch.Tensor, matrices: list[dict[str, np.ndarray]],
                      node_mask: torch.Tensor, names: list[str]) -> torch.Tensor:
    """The LaneConv block on every node of [B, P, S, d] with the node matrices written out (each sample's
    ``node_matrices``), its output masked at the end: the form it replaces."""
    b, p, s, d = x.shape
    masked = (x * node_mask[..., None]).reshape(b, p * s, d)
    y = block.conv.center(x).reshape(b, p * s, d)
    weight = block.conv.relations.weight
    for r, name in enumerate(names):
        a = torch.tensor(np.stack([m[name] for m in matrices]), dtype=x.dtype)
        y = y + a @ masked @ weight[:, r * d:(r + 1) * d].T
    y = block.norm2(block.linear(F.relu(block.norm1(y.view(b, p, s, d)))))
    return F.relu(y + x) * node_mask[..., None]


def test_laneconv_block_at_the_valid_nodes_equals_the_full_layout():
    lanes, centres, node_mask = random_graphs(batch=3, lanes=6, seed=0)
    graph = LaneGraph(lanes, centres, node_mask, DILATIONS)
    matrices = [node_matrices({k: v[i].double().numpy() for k, v in lanes.items()}, centres[i].numpy())
                for i in range(3)]
    torch.manual_seed(0)
    block = LaneConvBlock(5, len(graph.names())).double()
    x = torch.randn(3, 6, S, 5, dtype=torch.float64, requires_grad=True)
    outputs, grads = [], []
    for forward in (lambda: block(x, graph), lambda: full_layout_block(block, x, matrices, node_mask, graph.names())):
        block.zero_grad()
        x.grad = None
        y = forward()
        (y * torch.linspace(-1, 1, y.numel(), dtype=y.dtype).view_as(y)).sum().backward()
        outputs.append(y.detach())
        grads.append([x.grad.clone(), *(q.grad.clone() for q in block.parameters())])
    assert node_mask.any() and not node_mask.all()
    torch.testing.assert_close(outputs[0], outputs[1], rtol=1e-10, atol=1e-10)
    for got, want in zip(*grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)


def test_laneconv_block_without_a_valid_node_is_zero():
    lanes, centres, node_mask = random_graphs(batch=2, lanes=3, seed=1)
    graph = LaneGraph(lanes, centres, torch.zeros_like(node_mask), DILATIONS)  # a frame with no lane nearby
    x = torch.randn(2, 3, S, 5, dtype=torch.float64, requires_grad=True)
    y = LaneConvBlock(5, len(graph.names())).double()(x, graph)
    y.sum().backward()
    assert not y.any() and not x.grad.any()


def conv_first_actor_net(net: ActorNet, x: torch.Tensor) -> torch.Tensor:
    """ActorNet with its nn.Conv1d and nn.GroupNorm modules on [N, C, T] (the form ``conv_norm`` replaces)."""
    def res(block, h):
        y = block.norm2(block.conv2(F.relu(block.norm1(block.conv1(h)))))
        return F.relu(y + block.skip(h))

    h, levels = x.transpose(1, 2), []
    for group in net.groups:
        for block in group:
            h = res(block, h)
        levels.append(h)
    out = net.lateral[-1](levels[-1])
    for level, lateral in zip(levels[-2::-1], list(net.lateral)[-2::-1], strict=True):
        out = F.interpolate(out, size=level.shape[-1], mode="linear", align_corners=False) + lateral(level)
    return res(net.output, out)[:, :, -1]


def test_actor_net_channels_last_equals_its_convolutions():
    torch.manual_seed(0)
    net = ActorNet(16)
    for p in net.parameters():  # the norms' affine terms away from 1 and 0
        p.data.add_(0.1 * torch.randn_like(p))
    x = torch.randn(7, 6, 3, requires_grad=True)
    outputs, grads = [], []
    for forward in (net, lambda h: conv_first_actor_net(net, h)):
        net.zero_grad()
        x.grad = None
        y = forward(x)
        (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
        outputs.append(y.detach())
        grads.append([x.grad.clone(), *(p.grad.clone() for p in net.parameters())])
    torch.testing.assert_close(outputs[0], outputs[1], rtol=1e-5, atol=1e-5)
    for got, want in zip(*grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_laneconv_refuses_dilations_past_two_lanes():
    lanes, centres = tiny_graph()
    with pytest.raises(InputError, match="dilations"):
        LaneGraph({k: torch.tensor(v)[None] for k, v in lanes.items()}, torch.tensor(centres)[None],
                  torch.ones(1, 4, S, dtype=torch.bool), (1, 2 * S))


def test_the_model_needs_the_lane_graph_and_the_ego_history():
    cfg = compose_config("train", ["experiment=baseline/lanegcn_perturb"]).model
    parts = {k: dict(cfg[k]) for k in ("inputs", "transformer", "encoder", "head")}
    with pytest.raises(InputError, match="lane_graph"):
        LaneGCN({**parts["inputs"], "lane_graph": False}, parts["transformer"], parts["encoder"], parts["head"])
    with pytest.raises(InputError, match="ego_mode must be history"):
        LaneGCN({**parts["inputs"], "ego_mode": "position", "ego_dim": 7}, parts["transformer"], parts["encoder"],
                parts["head"])


@pytest.fixture(scope="module")
def lanegcn_checkpoints(cfg_train, tmp_path_factory) -> dict[str, Path]:
    return checks.train_tiny(cfg_train, tmp_path_factory, "lanegcn_perturb")


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_lanegcn_trains_and_its_checkpoint_names_its_policy(lanegcn_checkpoints, dataset):
    module = checks.check_trained(lanegcn_checkpoints[dataset], "lanegcn_perturb", LaneGCNModule)
    assert module.hparams["inputs"]["lane_graph"] and module.hparams["inputs"]["ego_perturb"]["prob"] == 0.5


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_lanegcn_evaluates_closed_and_open_loop_by_its_checkpoint(lanegcn_checkpoints, cfg_eval, tmp_path, dataset):
    checks.check_evaluates(lanegcn_checkpoints[dataset], cfg_eval, tmp_path, dataset, "lanegcn_perturb")


def test_the_datamodule_feeds_the_lane_graph(cfg_train, tmp_path):
    cfg = cfg_train(tmp_path, "dataset=nuplan", model=TINY_BASELINES["lanegcn_perturb"])
    datamodule = instantiate(cfg.datamodule, _convert_="all")
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    for key in LANE_GRAPH_KEYS:
        assert batch[key].dtype == torch.bool and batch[key].shape[-2:] == (30, 30)
    assert batch["lane_successor"].any() and batch["lane_left"].any()
    # a link only between used lane slots
    used = batch["lanes_mask"][:, :, :, None] & batch["lanes_mask"][:, :, None, :]
    assert not (batch["lane_successor"] & ~used).any()


def test_paper_size_has_table_1s_parameter_count(capsys):
    checks.check_paper_size("baseline/lanegcn_perturb", 2.0e6, capsys)


def test_sample_cpu_size(tmp_path):
    cfg, datamodule = checks.sample_cpu_config("lanegcn_perturb", tmp_path, width=32)
    assert cfg.model.encoder.local_layers == 1 and datamodule.input_spec.lane_graph
    assert cfg.model.transformer.d_model // cfg.model.transformer.num_heads == 16  # the paper's width per head

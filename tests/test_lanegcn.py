"""LaneGCN-perturb: the LaneConv against a numpy transcription of Y = X W0 + sum_r A_r X W_r (the node adjacency
built explicitly, its dilations as matrix powers); trained a few steps on both samples, its checkpoint evaluated
closed and open loop through evaluate(); Table 1's parameter count; the sample_cpu config."""

from __future__ import annotations

from pathlib import Path

import baseline_checks as checks
import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from train_helpers import TINY_BASELINES

from modules.baselines.lanegcn import LaneConv, LaneGCN, LaneGCNModule, LaneGraph
from modules.batch import LANE_GRAPH_KEYS
from pipelines.config import compose_config
from pipelines.errors import InputError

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
    got = conv(x, graph)[0].detach().numpy().reshape(-1, d)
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
    cfg, datamodule = checks.sample_cpu_config("lanegcn_perturb", tmp_path)
    assert cfg.model.encoder.local_layers == 1 and datamodule.feature_config.lane_graph

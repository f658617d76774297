"""Open-loop metrics against a direct numpy transcription of their definitions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modules.metrics.open_loop import NAMES, OpenLoopMetrics

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def reference(traj: np.ndarray, probs: np.ndarray, target: np.ndarray, mask: np.ndarray, miss: float = 2.0):
    """Per-sample definitions, then the mean over samples with a valid step: ADE / FDE of the most probable
    mode, minADE / minFDE over modes, miss = minFDE > ``miss``, Brier = minFDE + (1 - p_best)^2."""
    rows = []
    for b in range(len(traj)):
        steps = np.flatnonzero(mask[b])
        if steps.size == 0:
            continue
        err = np.sqrt(((traj[b][:, steps, :2] - target[b][steps, :2]) ** 2).sum(-1))  # [K, n]
        ade, fde = err.mean(axis=1), err[:, -1]
        p = probs[b] / probs[b].sum()
        top, best = int(np.argmax(p)), int(np.argmin(fde))
        rows.append([ade[top], fde[top], ade.min(), fde.min(), float(fde.min() > miss), fde.min() + (1 - p[best]) ** 2])
    return dict(zip(NAMES, np.mean(rows, axis=0), strict=True)), len(rows)


def random_batch(seed: int, b: int = 64, k: int = 6, t: int = 30):
    """Trajectories [B, K, T, 3] (with a yaw channel) around random-walk targets, unnormalised probabilities,
    masks mixing prefixes, holes and empty rows; NaN in the target's padding."""
    rng = np.random.RandomState(seed)
    target = np.concatenate([np.cumsum(rng.normal(0, 1, (b, t, 2)), axis=1), rng.normal(size=(b, t, 1))], -1)
    scale = rng.uniform(0.3, 6.0, (b, 1, 1, 1)) * rng.uniform(0.5, 1.5, (b, k, 1, 1))
    traj = target[:, None] + rng.normal(0, 1, (b, k, t, 3)) * scale
    probs = rng.uniform(0.01, 5.0, (b, k))
    mask = rng.uniform(size=(b, t)) < 0.7  # holes everywhere
    lengths = rng.randint(1, t + 1, b)
    prefix = np.arange(b) % 3 == 0
    mask[prefix] = np.arange(t)[None] < lengths[prefix, None]
    mask[[5, 17]] = False
    mask[7] = False
    mask[7, 0] = True  # a single valid step: the first
    target = np.where(mask[..., None], target, np.nan)
    return traj, probs, target, mask


def as_torch(*arrays):
    return [torch.tensor(a) for a in arrays]


def test_hand_case():
    """One sample, two modes: errors [1, 1] and [0, 3], probabilities 1:3."""
    target = torch.zeros(1, 2, 2, dtype=torch.float64)
    traj = torch.tensor([[[[1.0, 0.0], [0.0, 1.0]], [[0.0, 0.0], [0.0, 3.0]]]], dtype=torch.float64)
    metric = OpenLoopMetrics()
    metric.update(traj, torch.tensor([[1.0, 3.0]]), target, torch.ones(1, 2, dtype=torch.bool))
    got = {name: value.item() for name, value in metric.compute().items()}
    assert got == pytest.approx({"ade": 1.5, "fde": 3.0, "min_ade": 1.0, "min_fde": 1.0, "miss_rate": 0.0,
                                 "brier_min_fde": 1.0 + 0.75**2})


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_numpy_transcription(seed):
    traj, probs, target, mask = random_batch(seed)
    want, count = reference(traj, probs, target, mask)
    assert count == len(traj) - 2 and 0.05 < want["miss_rate"] < 0.95
    metric = OpenLoopMetrics()
    metric.update(*as_torch(traj, probs, target, mask))
    assert metric.count.item() == count
    got = metric.compute()
    for name in NAMES:
        assert got[name].item() == pytest.approx(want[name], rel=1e-12), name


def test_batches_accumulate_and_empty_samples_are_excluded():
    """Two updates equal one over the concatenation; a batch of empty samples changes nothing."""
    traj, probs, target, mask = random_batch(3, b=20)
    whole = OpenLoopMetrics()
    whole.update(*as_torch(traj, probs, target, mask))
    split = OpenLoopMetrics()
    split.update(*as_torch(traj[:7], probs[:7], target[:7], mask[:7]))
    split.update(*as_torch(traj[7:], probs[7:], target[7:], mask[7:]))
    split.update(*as_torch(traj[:4], probs[:4], target[:4], np.zeros_like(mask[:4])))
    assert split.count.item() == whole.count.item()
    for name, value in whole.compute().items():
        assert split.compute()[name].item() == pytest.approx(value.item(), rel=1e-12), name
    per = OpenLoopMetrics().per_sample(*as_torch(traj, probs, target, mask))
    assert per["valid"].tolist() == mask.any(axis=1).tolist()


def test_miss_threshold():
    traj, probs, target, mask = random_batch(4)
    for threshold in (0.5, 2.0, 4.0):
        metric = OpenLoopMetrics(miss_threshold=threshold)
        metric.update(*as_torch(traj, probs, target, mask))
        want, _ = reference(traj, probs, target, mask, miss=threshold)
        assert metric.compute()["miss_rate"].item() == pytest.approx(want["miss_rate"], rel=1e-12)

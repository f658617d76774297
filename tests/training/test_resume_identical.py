"""Issue 26, items 6 and 7: a run stopped and resumed ends with the weights, optimiser state and metrics.csv of the
run that never stopped, byte for byte; and last.ckpt holds the step a run ends on, validated or not."""

from __future__ import annotations

import torch
from train_helpers import run_train_py

from modules.lightning_module import read_checkpoint

COMMON = ("trainer.val_check_interval=2", "logger=csv")


def states(ckpt) -> tuple[dict, dict, int]:
    checkpoint = read_checkpoint(ckpt)
    return checkpoint["state_dict"], checkpoint["optimizer_states"][0], checkpoint["global_step"]


def assert_equal_trees(a, b, where: str = "") -> None:
    """Tensors equal exactly, containers alike, other leaves equal."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_equal_trees(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_equal_trees(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_a_resumed_run_is_the_uninterrupted_run(shards, tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert run_train_py(shards, whole, "trainer.max_steps=6", *COMMON).returncode == 0
    first = run_train_py(shards, parts, "trainer.max_steps=3", *COMMON)  # stops between two validations
    assert first.returncode == 0, first.stderr[-2000:]
    assert "trained 3 steps" in first.stdout
    assert states(parts / "checkpoints" / "last.ckpt")[2] == 3  # the step it ended on, not the validated 2
    second = run_train_py(shards, parts, "trainer.max_steps=6", *COMMON)
    assert second.returncode == 0, second.stderr[-2000:]
    assert "(resumed at step 3)" in second.stdout
    weights_a, optimiser_a, step_a = states(whole / "checkpoints" / "last.ckpt")
    weights_b, optimiser_b, step_b = states(parts / "checkpoints" / "last.ckpt")
    assert step_a == step_b == 6
    assert_equal_trees(weights_a, weights_b, "state_dict")
    assert_equal_trees(optimiser_a, optimiser_b, "optimizer")
    assert (whole / "metrics.csv").read_bytes() == (parts / "metrics.csv").read_bytes()

"""python -m pipelines.tools.step_ab on the small sample with the tiny model: both sides timed on the same batches,
the ratio of their mean step times inside the range of the per-step ratios, and its JSON file."""

from __future__ import annotations

import json

import pytest
from train_helpers import SMALL_DATA, TINY_MODEL

from pipelines.tools import step_ab

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_two_setups_timed_side_by_side(shards, tmp_path, capsys):
    out = tmp_path / "step_ab.json"
    common = [f"paths.shards_dir={shards}", "size=sample_cpu", *SMALL_DATA, *TINY_MODEL]
    assert step_ab.main([*common, "--a", "model.transformer.dropout_draws=bernoulli",
                         "--b", "model.transformer.dropout_draws=bits16", "--steps", "3", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["timed_steps"] == 3 and report["threads"] == 1
    ms = report["step_cpu_ms"]
    assert ms["a"] > 0 and ms["b"] > 0
    assert report["ratio_b_over_a"] == pytest.approx(ms["b"] / ms["a"], abs=2e-3)
    low, high = report["per_step_ratio_range"]  # a ratio of sums is a weighted mean of the per-step ratios
    assert low - 1e-3 <= report["ratio_b_over_a"] <= high + 1e-3
    assert report["b"] == ["model.transformer.dropout_draws=bits16"]
    assert "B/A" in capsys.readouterr().out

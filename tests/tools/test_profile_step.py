"""python -m pipelines.tools.profile_step on the small sample with the tiny model: a report whose rows add up to the
step, every model part timed, the run's overheads per 1000 steps, the FLOP fraction, and its JSON file."""

from __future__ import annotations

import json

import pytest
from train_helpers import SMALL_DATA, TINY_MODEL

from pipelines.tools import profile_step

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_profile_accounts_for_the_whole_step(shards, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(profile_step, "OUT", tmp_path / "bench")
    overrides = [f"paths.shards_dir={shards}", "logger=csv", "callbacks.progress.refresh_rate=0", "size=sample_cpu",
                 *SMALL_DATA, *TINY_MODEL]
    assert profile_step.main(["--steps", "4", "--warmup", "1", "--run-dir", str(tmp_path / "run"), *overrides]) == 0
    report = json.loads((tmp_path / "bench" / "profile_step_sample_cpu.json").read_text())
    assert report["timed_steps"] == 3 and report["batch"] == 2
    assert sum(report["per_step_share"].values()) == pytest.approx(1.0, abs=2e-3)
    for part in ("scene encoder", "causal network", "mixture head", "NMS sampling", "sector",
                 "MPC solve + implicit step", "loss"):
        assert report["per_step_ms"][f"forward: {part}"] > 0, part
    assert report["per_step_ms"]["backward"] > 0 and report["per_step_ms"]["loader: windows (read + build)"] > 0
    assert report["closing_s"]["validation pass"] > 0 and report["closing_s"]["checkpoint saves"] > 0
    per_1000 = report["per_1000_steps_s"]
    assert per_1000["steps"] == pytest.approx(report["step_ms"], rel=1e-3)
    assert 0 < report["flop_fraction_of_peak"] < report["flop_fraction_of_peak_compute_only"] < 1
    assert "forward: scene encoder" in capsys.readouterr().out

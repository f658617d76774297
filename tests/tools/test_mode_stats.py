"""The diagnosis tool of docs/learning.md on the session's tiny checkpoint: its statistics are the open-loop
metrics of the same windows and medians that respect their order; a missing checkpoint is one line."""

from __future__ import annotations

import subprocess
import sys

from pipelines.tools.mode_stats import mode_stats


def test_mode_stats_of_a_checkpoint(checkpoint):
    stats = mode_stats(checkpoint, batches=2)
    assert stats["model"]["min_ade"] <= stats["model"]["ade"] + 1e-9
    assert stats["constant_velocity"]["min_ade"] == stats["constant_velocity"]["ade"]  # one trajectory
    assert 0.0 <= stats["median_clamped"] <= 1.0 and 0.0 < stats["median_top_pi"] <= 1.0
    assert stats["median_top_sigma_m"] > 0.0


def test_a_missing_checkpoint_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipelines.tools.mode_stats", str(tmp_path / "no.ckpt")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stderr.strip() == f"error: checkpoint not found: {tmp_path / 'no.ckpt'}"

"""The plan-by-plan closed-loop trace on the session's tiny checkpoint: it starts on the log, traces one plan per
second with finite plan deviations, and a missing
checkpoint is one line."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from pipelines.tools.plan_trace import plan_trace


def test_the_trace_starts_on_the_log_and_traces_a_plan_a_second(cfg_eval, checkpoint, tmp_path):
    cfg = cfg_eval(tmp_path, "lyft", f"ckpt={checkpoint}", "split=train", "num_scenes=1")
    trace = plan_trace(cfg, every_s=1.0)
    assert trace["scene_id"].nunique() == 1 and len(trace) >= 2
    first = trace.iloc[0]
    assert first["time_s"] == pytest.approx(0.0) and first["deviation_m"] == pytest.approx(0.0, abs=1e-9)
    assert first["heading_error_rad"] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(np.diff(trace["time_s"]), 1.0, atol=0.05)  # the sample's 10 Hz frames, 1 s apart
    columns = [f"{who}_{s}s_deviation_m" for who in ("plan", "mode") for s in (1, 3)]
    assert np.isfinite(trace[columns].to_numpy()).all() and (trace[columns].to_numpy() >= 0).all()


def test_a_missing_checkpoint_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipelines.tools.plan_trace", f"ckpt={tmp_path / 'no.ckpt'}"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stderr.strip() == f"error: checkpoint not found: {tmp_path / 'no.ckpt'}"

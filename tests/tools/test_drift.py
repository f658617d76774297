"""The closed-loop drift tool against hand computations: a rollout that drives straight at a fixed heading error
off a straight logged path leaves the 2 m corridor when the geometry says, its deviations equal shapely's
distances to the logged path on a curved log, and a folder without rollouts is one line."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from shapely.geometry import LineString, Point

from pipelines.tools.drift import drift, run_line, scene_trace


def write_rollout(run_dir, scene_id, t, sim, log, sim_yaw, log_yaw):
    (run_dir / "rollouts").mkdir(parents=True, exist_ok=True)
    frame = pd.DataFrame({"scene_id": scene_id, "seed": 0, "step": np.arange(len(t)), "time_s": t,
                          "simulated": np.arange(len(t)) > 0, "sim_x": sim[:, 0], "sim_y": sim[:, 1],
                          "sim_yaw": sim_yaw, "log_x": log[:, 0], "log_y": log[:, 1], "log_yaw": log_yaw})
    frame.to_parquet(run_dir / "rollouts" / "part-000.parquet")


def test_a_heading_error_leaves_the_corridor_when_the_geometry_says(tmp_path):
    t = np.arange(51) * 0.1
    speed, error = 10.0, 0.1
    log = np.column_stack([speed * t * 1.5, np.zeros_like(t)])  # the log drives further: the path covers the sim
    sim = np.column_stack([speed * t * math.cos(error), speed * t * math.sin(error)])
    write_rollout(tmp_path / "run", "s/0", t, sim, log, np.full_like(t, error), np.zeros_like(t))
    summary, traces = drift({"model": tmp_path / "run"})
    row = summary.iloc[0]
    # lateral offset v t sin(error) first exceeds 2 m at the first frame after t = 2 / (v sin(error)) = 2.0033 s
    expected = math.ceil(2.0 / (speed * math.sin(error)) / 0.1) * 0.1
    assert row["leave_s"] == pytest.approx(expected)
    assert row["heading_error_at_leave_rad"] == pytest.approx(error)
    assert row["max_deviation_m"] == pytest.approx(speed * 5.0 * math.sin(error))
    assert row["sim_speed_mps"] == pytest.approx(speed) and row["log_speed_mps"] == pytest.approx(1.5 * speed)
    assert run_line("model", summary).startswith("model: 1/1 scenes leave the corridor (median 2.1 s")


def test_deviations_are_the_distances_to_the_logged_path(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(40) * 0.1
    log = np.column_stack([8 * t, 3 * np.sin(t)])  # a curved logged path
    sim = log + rng.normal(0.0, 1.5, log.shape)
    rows = pd.DataFrame({"step": np.arange(40), "time_s": t, "sim_x": sim[:, 0], "sim_y": sim[:, 1],
                         "sim_yaw": np.zeros(40), "log_x": log[:, 0], "log_y": log[:, 1], "log_yaw": np.zeros(40)})
    trace = scene_trace(rows.sample(frac=1.0, random_state=0))  # row order must not matter
    path = LineString(log)
    np.testing.assert_allclose(trace["deviation_m"], [path.distance(Point(p)) for p in sim], atol=1e-9)


def test_a_folder_without_rollouts_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipelines.tools.drift", str(tmp_path), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    expected = f"error: {tmp_path}: no rollouts/part-*.parquet (a closed-loop evaluate.py run folder)"
    assert proc.stderr.strip() == expected

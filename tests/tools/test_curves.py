"""The curves tool reads a run's CSV log (the validations only) and draws its figure; a run without one is a
one-line error."""

from __future__ import annotations

import subprocess
import sys

import pandas as pd

from pipelines.tools.curves import plot_curves, validation_curves


def csv_run(root, rows):
    log = root / "csv" / "version_0"
    log.mkdir(parents=True)
    pd.DataFrame(rows).to_csv(log / "metrics.csv", index=False)
    return root


def test_validation_rows_are_read_and_drawn(tmp_path):
    run = csv_run(tmp_path / "run", [
        {"step": 4, "train/loss": 3.0, "val/ade": None, "val/min_ade": None, "val/loss": None},
        {"step": 9, "train/loss": None, "val/ade": 1.5, "val/min_ade": 1.0, "val/loss": 2.0},
        {"step": 19, "train/loss": None, "val/ade": 0.8, "val/min_ade": 0.6, "val/loss": 1.2},
    ])
    curves = validation_curves(run)
    assert curves["step"].tolist() == [9, 19] and curves["val/ade"].tolist() == [1.5, 0.8]
    out = tmp_path / "curves.png"
    plot_curves({"a run": run}, out, reference_ade=0.9)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_run_without_a_csv_log_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipelines.tools.curves", str(tmp_path), "--out",
                           str(tmp_path / "x.png")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stderr.strip().startswith(f"error: {tmp_path}: no csv/")

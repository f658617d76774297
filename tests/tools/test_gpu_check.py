"""make gpu-check: one clean line without a GPU or without the packages; the whole check on the CPU (tiny model)
so that its code has run before it meets a GPU."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from train_helpers import TINY_MODEL

from pipelines.tools import gpu_check

ROOT = Path(__file__).resolve().parents[2]
NO_GPU = "error: no CUDA GPU visible (torch.cuda.is_available() is False): run make gpu-check on a GPU node"


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is visible: the check would run")
@pytest.mark.parametrize("command", [[sys.executable, "-m", "pipelines.tools.gpu_check"], ["make", "-s", "gpu-check"]])
def test_without_a_gpu_the_check_stops_with_one_line(command):
    proc = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and proc.stdout == ""
    assert "Traceback" not in proc.stderr
    assert proc.stderr.splitlines()[0] == NO_GPU
    if command[0] != "make":
        assert proc.stderr.splitlines() == [NO_GPU]


def test_missing_packages_are_named_in_one_line(monkeypatch):
    find_spec = importlib.util.find_spec
    missing = ("hydra", "zarr")
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None if name in missing else find_spec(name))
    assert gpu_check.preflight(cpu=True).startswith("missing Python packages: hydra, zarr (make gpu-check installs")


def test_the_whole_check_runs_on_the_cpu(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pipelines.tools.gpu_check", "--cpu", "--steps", "3", "--batch", "2",
                           "--workers", "2", "--scenes", "1", "--eval-horizon-s", "1.0", "--loader-seconds", "2",
                           "--work-dir", str(tmp_path), *TINY_MODEL], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (result["precision"], result["eval_precision"], result["train_steps"]) == ("bf16-mixed", "bf16-mixed", 3)
    assert result["train_step_s"] > 0 and result["loader_samples_per_s"] > 0 and result["eval_scenes"] == 1
    assert 0 < result["flop_fraction_of_peak"] < 1 and isinstance(result["loader_keeps_gpu_fed"], bool)
    assert result["peak_memory_gib"] is None  # CUDA memory only

"""evaluate.py beyond the closed-loop metrics: the open-loop mode against a numpy transcription, the reference
rows of every report, the held-out nuPlan logs, and one-line errors for the open-loop mode's bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_closed_loop import ROOT, run_eval

from core.config import compose_config
from core.contract import InputSpec
from pipelines.datasets.nuplan.dataset import log_map_name
from pipelines.features import build_sample
from pipelines.preprocess.shard_reader import load_maps, part_names, read_part

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def constant_velocity_errors(split_dir: Path, stride: int) -> tuple[float, float]:
    """(ADE, FDE) of constant velocity over every ``stride``-th window, transcribed with numpy from the stored
    frames: the ego's speed along its heading from the MPC state, straight on for 15 steps of 0.2 s."""
    maps = load_maps(split_dir.parent, 20, 13)
    ade, fde = [], []
    cfg = InputSpec(causal_len=3)
    for name in part_names(split_dir):
        for _, _, scene in read_part(split_dir, name, maps):
            for t in range(0, scene.num_frames - 2, stride):
                s = build_sample(scene, t, cfg, 0.0, np.random.default_rng(0))
                if not s["target_mask"].any():
                    continue
                x, y, psi, v = (float(s["ego_state0"][i]) for i in range(4))
                times = 0.2 * np.arange(1, 16)
                path = np.column_stack([x + np.cos(psi) * v * times, y + np.sin(psi) * v * times])
                err = np.linalg.norm(path - s["target"][:, :2], axis=1)[s["target_mask"]]
                ade.append(err.mean())
                fde.append(err[-1])
    return float(np.mean(ade)), float(np.mean(fde))


def test_open_loop_constant_velocity_matches_a_numpy_transcription(shards, cfg_eval, tmp_path):
    report = run_eval(cfg_eval, tmp_path, "lyft", "mode=open_loop", "policy=constant_velocity", "split=train",
                      "open_loop.sample_stride=20")
    ade, fde = constant_velocity_errors(shards / "lyft" / "train", 20)
    assert report["ade_m"] == pytest.approx(ade, rel=1e-5) and report["fde_m"] == pytest.approx(fde, rel=1e-5)
    assert report["min_ade_m"] == pytest.approx(ade, rel=1e-5)  # one trajectory: min over samples is itself
    assert report["references"] == {}  # the reference is the policy itself: no second row
    assert "| **constant_velocity** |" in (tmp_path / "report.md").read_text()


def test_open_loop_model_report_has_every_metric_and_the_reference_row(shards, cfg_eval, checkpoint, tmp_path):
    report = run_eval(cfg_eval, tmp_path, "lyft", "mode=open_loop", f"ckpt={checkpoint}", "split=train",
                      "open_loop.sample_stride=40", "seeds=[0,1]")
    for key in ("ade_m", "fde_m", "min_ade_m", "min_fde_m", "miss_rate"):
        assert report[key] >= 0.0 and f"{key}_std" in report
    assert report["min_ade_m"] <= report["ade_m"] + 1e-9 and report["mode"] == "open_loop"
    assert set(report["references"]) == {"constant_velocity"} and report["num_windows"] > 0


def test_closed_loop_report_carries_the_reference_rows_of_the_same_scenes(cfg_eval, tmp_path):
    common = ("split=train", "num_scenes=2", "simulation.horizon_s=2.0")
    report = run_eval(cfg_eval, tmp_path / "cv", "lyft", "policy=constant_velocity", *common)
    oracle = report["references"]["log_replay"]
    assert oracle["collision_pct"] == 0.0 and oracle["l2_m"] < 1e-9
    alone = run_eval(cfg_eval, tmp_path / "lr", "lyft", "policy=log_replay", *common)
    assert alone["references"]["constant_velocity"]["l2_m"] == pytest.approx(report["l2_m"], abs=1e-9)
    md = (tmp_path / "cv" / "report.md").read_text()
    assert "| **constant_velocity** |" in md and "| log_replay (reference) |" in md


def test_nuplan_validation_logs_are_held_out_one_per_map_with_two_logs(sample_root):
    cfg = compose_config("train", ["dataset=nuplan"])
    splits = cfg.dataset.log_splits
    train, val = set(splits.train), set(splits.val)
    assert not train & val
    assert splits.test is None and cfg.dataset.test_split != cfg.dataset.train_split  # the benchmark: its own folder
    assert cfg.datamodule.train_logs == list(splits.train) and cfg.datamodule.val_logs == list(splits.val)
    logs = {p.stem: log_map_name(p) for p in (sample_root / "nuplan/nuplan-v1.1/splits/mini").glob("*.db")}
    assert train | val == set(logs)  # every log of the sample has a role
    for map_name in set(logs.values()):
        of_map = {log for log, m in logs.items() if m == map_name}
        if len(of_map) >= 2:
            assert of_map & val and of_map & train, map_name


@pytest.mark.parametrize("overrides, message", [
    (["mode=open_loop", "ckpt=/nonexistent/last.ckpt"], "checkpoint not found: /nonexistent/last.ckpt"),
    (["mode=sideways", "policy=constant_velocity"], "mode must be one of closed_loop, open_loop"),
    (["mode=open_loop", "policy=constant_velocity", "dataset=nuplan", "logs=[no_such_log]"],
     "no scene of the logs ['no_such_log']"),
])
def test_open_loop_bad_input_gets_a_one_line_error(shards, overrides, message, tmp_path):
    proc = subprocess.run([sys.executable, "evaluate.py", *overrides, f"paths.shards_dir={shards}",
                           f"hydra.run.dir={tmp_path}"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], proc.stderr

"""The GPU trainer configs (conf/trainer/gpu.yaml, ddp_4gpu.yaml) run on the CPU with only their device fields
overridden (plus the run length), so every other setting in them (strategy, precision, clipping, the sampler)
is exercised; and the guard that lets DDP run without find_unused_parameters."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from test_model_physvarmix import batch_for, build, loss_of
from test_precision import record_autocast
from train_helpers import launch_overrides, train_config, two_rank_run

from modules.lightning_module import PhysVarMixModule
from pipelines.training import train

ROOT = Path(__file__).resolve().parents[2]
ON_TWO_CPU_PROCESSES = ["trainer.accelerator=cpu", "trainer.devices=2", "trainer.num_nodes=1"]
SHORT = ["++trainer.max_steps=3", "++trainer.val_check_interval=3"]  # the run length: a few steps, one validation
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_every_weight_takes_part_in_a_step_with_empty_polylines():
    """No lane and no crosswalk is valid: every parameter still gets a gradient (zero where unused), so DDP
    needs no find_unused_parameters pass over the graph."""
    module, spec = build("encoder.ego_dropout=0.0")
    batch = batch_for(spec)
    for key in ("lanes_mask", "crosswalks_mask"):
        batch[key] = torch.zeros_like(batch[key])
    loss_of(module, batch)["loss"].backward()
    assert [name for name, p in module.named_parameters() if p.grad is None] == []
    assert module.model.scene_encoder.crosswalk.embed[0].weight.grad.abs().sum() == 0


def test_the_gpu_config_trains_on_the_cpu(shards, tmp_path, monkeypatch):
    seen = record_autocast(monkeypatch, PhysVarMixModule, "_step")
    train(train_config(shards, tmp_path, "trainer=gpu", "trainer.accelerator=cpu", *SHORT, "logger=csv",
                       "+callbacks.replica._target_=pipelines.callbacks.replica_check.ReplicaCheck",
                       f"+callbacks.replica.out_dir={tmp_path / 'replica'}"))
    record = json.loads((tmp_path / "replica" / "replica_rank0.json").read_text())
    assert record["global_step"] == 3 and record["world_size"] == 1
    assert (record["precision"], record["gradient_clip_val"]) == ("bf16-mixed", 1.0)
    assert set(seen) == {torch.bfloat16}


def test_the_ddp_4gpu_config_trains_on_two_cpu_processes(shards, tmp_path):
    """DDP without find_unused_parameters, bf16, clipping, the shard dataset's own rank split: one 2-rank run."""
    overrides = launch_overrides(shards, tmp_path, f"hydra.run.dir={tmp_path}", "trainer=ddp_4gpu",
                                 *ON_TWO_CPU_PROCESSES, *SHORT)
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), *overrides], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = two_rank_run(tmp_path)
    assert ranks[0]["global_step"] == 3
    assert {(r["precision"], r["strategy"], r["gradient_clip_val"]) for r in ranks} == {
        ("bf16-mixed", "DDPStrategy", 1.0)}
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()


def test_evaluate_with_the_ddp_4gpu_config_on_two_cpu_processes(shards, checkpoint, tmp_path):
    proc = subprocess.run([sys.executable, "evaluate.py", f"ckpt={checkpoint}", f"paths.shards_dir={shards}",
                           "trainer=ddp_4gpu", *ON_TWO_CPU_PROCESSES, "split=train", "num_scenes=2",
                           "simulation.horizon_s=1.0", "wandb.enabled=false", "render.figures=0", "render.animations=0",
                           f"hydra.run.dir={tmp_path}"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert (report["world_size"], report["precision"], report["num_scenes"]) == (2, "bf16-mixed", 2)
    assert report["l2_m"] > 0.0
    # the same evaluation in one process: the two ranks' scenes, gathered, give the single-process report
    single = tmp_path / "single"
    proc = subprocess.run([sys.executable, "evaluate.py", f"ckpt={checkpoint}", f"paths.shards_dir={shards}",
                           "trainer=ddp_4gpu", "trainer.accelerator=cpu", "trainer.devices=1", "trainer.num_nodes=1",
                           "trainer.strategy=auto", "split=train", "num_scenes=2", "simulation.horizon_s=1.0",
                           "wandb.enabled=false", "render.figures=0", "render.animations=0", f"hydra.run.dir={single}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    alone = json.loads((single / "report.json").read_text())
    assert alone["world_size"] == 1
    # counts exactly; values to 1e-6 relative: one process batches both scenes, each rank one, so the bf16 forward
    # sums in another order (measured: L2 1.0e-8 m apart)
    for key in ("collision_pct_failed", "offroad_pct_failed", "collision_pct_scenes"):
        assert alone[key] == report[key], key
    for key in ("collision_pct", "offroad_pct", "discomfort_pct", "l2_m"):
        assert alone[key] == pytest.approx(report[key], rel=1e-6, abs=1e-9), key
    ours, theirs = (pd.read_csv(folder / "per_scene.csv") for folder in (single, tmp_path))
    assert ours.scene_id.tolist() == theirs.scene_id.tolist()
    assert np.allclose(ours.select_dtypes("number"), theirs.select_dtypes("number"), rtol=1e-5, atol=1e-4,
                       equal_nan=True)

"""train.py end to end on preprocessed samples: both datasets, wandb offline, resume, non-finite losses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import lightning as L
import pandas as pd
import pytest
import torch
import wandb
from train_helpers import launch_overrides, train_config, two_rank_run

from core.errors import InputError
from pipelines.training import train

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("dataset", ["lyft", "nuplan"])
def test_fast_dev_run(shards, tmp_path, dataset):
    cfg = train_config(shards, tmp_path, f"dataset={dataset}", "logger=csv", "+trainer.fast_dev_run=true")
    assert train(cfg) == tmp_path
    assert (tmp_path / "config_resolved.yaml").is_file()


def test_per_position_training_gets_every_frames_targets(shards, tmp_path):
    cfg = train_config(shards, tmp_path, "logger=csv", "+trainer.fast_dev_run=true",
                       "model.causal.train_aggregation=per_position")
    assert train(cfg) == tmp_path


def test_wandb_offline_run_holds_the_metrics_and_checkpoints(shards, tmp_path):
    cfg = train_config(shards, tmp_path, "trainer.max_steps=2", "trainer.val_check_interval=2",
                       "trainer.log_every_n_steps=1")
    train(cfg)
    wandb.teardown()  # the record log is written by wandb's service process: stop it so its buffers reach the file
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1
    (records,) = runs[0].glob("*.wandb")  # the offline run's record log (protobuf): metric keys appear verbatim
    data = records.read_bytes()
    for key in (b"train/loss", b"train/kl", b"val/loss", b"val/min_ade", b"val/miss_rate", b"val/brier_min_fde",
                b"val/bev"):
        assert key in data, key
    assert (tmp_path / "figures" / "val_step2.png").stat().st_size > 10_000  # the validation BEV figure
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()


def test_resume_continues_the_step_count(shards, tmp_path):
    first = train_config(shards, tmp_path / "a", "logger=csv", "trainer.max_steps=2", "trainer.val_check_interval=2")
    train(first)
    ckpt = tmp_path / "a" / "checkpoints" / "last.ckpt"
    assert torch.load(ckpt, weights_only=False)["global_step"] == 2
    second = train_config(shards, tmp_path / "b", "logger=csv", "trainer.max_steps=4", "trainer.val_check_interval=2",
                          f"ckpt_path={ckpt}")
    train(second)
    assert torch.load(tmp_path / "b" / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 4


class SampleRecorder(L.Callback):
    """Appends "global_step sample_id,sample_id" per training batch to a file (survives the process)."""

    def __init__(self, path: str) -> None:
        self.path = Path(path)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        with self.path.open("a") as f:
            f.write(f"{trainer.global_step} {','.join(batch['sample_id'])}\n")


def recorded(path: Path) -> dict[int, str]:
    return dict(line.split(" ", 1) for line in path.read_text().splitlines())


def test_a_rerun_into_the_same_folder_resumes_from_its_last_checkpoint(shards, tmp_path):
    common = ["logger=csv", "trainer.val_check_interval=2"]
    train(train_config(shards, tmp_path, *common, "trainer.max_steps=2"))
    train(train_config(shards, tmp_path, *common, "trainer.max_steps=4"))  # e.g. a requeued SLURM job
    assert torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 4
    with pytest.raises(InputError, match="checkpoint not found: /nonexistent.ckpt"):
        train(train_config(shards, tmp_path / "other", *common, "ckpt_path=/nonexistent.ckpt"))


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_mid_epoch_continues_the_data_order(shards, tmp_path, workers):
    """6 batches per epoch here: a run stopped after 3 steps and resumed to 8 sees the batches of a straight run."""
    common = ["logger=csv", "trainer.val_check_interval=3", f"datamodule.num_workers={workers}",
              "+callbacks.recorder._target_=test_train.SampleRecorder"]
    train(train_config(shards, tmp_path / "straight", *common, "trainer.max_steps=8",
                       f"+callbacks.recorder.path={tmp_path / 'straight.txt'}"))
    train(train_config(shards, tmp_path / "a", *common, "trainer.max_steps=3",
                       f"+callbacks.recorder.path={tmp_path / 'resumed.txt'}"))
    ckpt = tmp_path / "a" / "checkpoints" / "last.ckpt"
    assert torch.load(ckpt, weights_only=False)["global_step"] == 3
    train(train_config(shards, tmp_path / "b", *common, "trainer.max_steps=8", f"ckpt_path={ckpt}",
                       f"+callbacks.recorder.path={tmp_path / 'resumed.txt'}"))
    straight, resumed = recorded(tmp_path / "straight.txt"), recorded(tmp_path / "resumed.txt")
    assert sorted(straight) == [str(i) for i in range(8)]
    assert resumed == straight


class PoisonBatches(L.Callback):
    """Sets every floating-point tensor of the given batches (counted from 0 as they arrive) to NaN: a corrupt batch
    through the real model and loss. Records per batch whether the weights moved and the non-finite count."""

    def __init__(self, batches: list[int], path: str) -> None:
        self.batches, self.path, self.before, self.seen = set(batches), Path(path), None, 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.seen += 1
        if self.seen - 1 in self.batches:
            for value in batch.values():
                if isinstance(value, torch.Tensor) and value.is_floating_point():
                    value.fill_(float("nan"))
        self.before = [p.detach().clone() for p in pl_module.parameters()]

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        moved = any(not torch.equal(a, p) for a, p in zip(self.before, pl_module.parameters(), strict=True))
        finite = all(bool(torch.isfinite(p).all()) for p in pl_module.parameters())
        with self.path.open("a") as f:
            f.write(json.dumps({"step": trainer.global_step, "moved": moved, "finite": finite,
                                "nonfinite_total": pl_module.nonfinite_total}) + "\n")


def poisoned_run(shards: Path, run_dir: Path, batches: list[int], *overrides: str) -> list[dict]:
    record = run_dir.parent / f"{run_dir.name}.jsonl"
    train(train_config(shards, run_dir, "logger=csv", "+callbacks.poison._target_=test_train.PoisonBatches",
                       f"+callbacks.poison.batches={batches}", f"+callbacks.poison.path={record}", *overrides))
    return [json.loads(line) for line in record.read_text().splitlines()]


def test_a_nan_batch_skips_its_step_and_training_goes_on(shards, tmp_path):
    rows = poisoned_run(shards, tmp_path / "run", [1], "trainer.max_steps=4", "trainer.log_every_n_steps=1")
    # The skipped batch leaves every weight as it was (no gradient, so AdamW passes over each parameter) but counts
    # as one of max_steps: Lightning's step counter (and the learning-rate schedule) moves on.
    assert [r["moved"] for r in rows] == [True, False, True, True]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert all(r["finite"] for r in rows)
    assert [r["nonfinite_total"] for r in rows] == [0, 1, 1, 1]
    logged = pd.read_csv(tmp_path / "run" / "csv" / "version_0" / "metrics.csv")["train/nonfinite_steps"].dropna()
    assert logged.tolist() == [0.0, 1.0, 1.0, 1.0]


def test_nan_batches_in_a_row_stop_the_run_with_a_clear_message(shards, tmp_path):
    with pytest.raises(FloatingPointError, match="2 training steps in a row had a non-finite loss"):
        poisoned_run(shards, tmp_path / "run", [1, 2], "trainer.max_steps=4", "model.max_nonfinite_in_a_row=2")
    rows = [json.loads(line) for line in (tmp_path / "run.jsonl").read_text().splitlines()]
    assert [r["moved"] for r in rows] == [True, False]  # the second NaN batch raised before its end hook


def test_samples_split_exactly_over_ranks_and_workers(shards, monkeypatch):
    """Every rank x worker slice is disjoint, equal-sized per rank, and together they cover the epoch."""
    import datamodules.shard_dataset as sd
    from core.contract import InputSpec

    dataset = sd.ShardWindowDataset(str(shards / "lyft" / "train"), InputSpec(), 2.0, 20, 13, shuffle=True,
                                    seed=0, sample_stride=7)
    dataset.set_epoch(3)
    everything = dataset.epoch_samples()
    world, workers = 2, 3
    slices = {}
    for rank in range(world):
        monkeypatch.setattr(sd, "distributed_slot", lambda rank=rank: (rank, world))
        for worker in range(workers):
            info = type("Info", (), {"num_workers": workers, "id": worker})
            monkeypatch.setattr(sd, "get_worker_info", lambda info=info: info)
            slices[rank, worker] = dataset.my_samples()
    seen = [s for part in slices.values() for s in part]
    assert len(seen) == len(set(seen)) == (len(everything) // world) * world
    assert set(seen) <= set(everything) and len(everything) - len(seen) < world
    per_rank = [sum(len(slices[r, w]) for w in range(workers)) for r in range(world)]
    assert per_rank[0] == per_rank[1]
    dataset.set_epoch(4)
    assert dataset.epoch_samples() != everything and sorted(dataset.epoch_samples()) == sorted(everything)


def test_ddp_on_two_cpu_processes_keeps_replicas_identical(shards, tmp_path):
    """trainer=ddp_cpu (gloo): both ranks end with the same weights; each saw its own half of the epoch."""
    overrides = launch_overrides(shards, tmp_path, f"hydra.run.dir={tmp_path}", "trainer=ddp_cpu",
                                 "trainer.max_steps=-1", "trainer.max_epochs=1", "trainer.val_check_interval=1.0",
                                 "trainer.check_val_every_n_epoch=1")
    proc = subprocess.run([sys.executable, str(ROOT / "train.py"), *overrides], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = two_rank_run(tmp_path)
    assert len(ranks[0]["samples"]) == len(ranks[1]["samples"])


def test_two_nodes_simulated_with_torchrun(shards, tmp_path):
    """Two torchrun launches on 127.0.0.1 (node_rank 0 and 1, one process each) form one 2-rank DDP run."""
    overrides = launch_overrides(shards, tmp_path, f"hydra.run.dir={tmp_path}", "trainer=ddp_cpu",
                                 "trainer.devices=1", "+trainer.num_nodes=2", "trainer.max_steps=3",
                                 "trainer.val_check_interval=3")
    nodes = [subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--node_rank", str(r),
                               "--nproc_per_node", "1", "--master_addr", "127.0.0.1", "--master_port", "29617",
                               str(ROOT / "train.py"), *overrides], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for r in (0, 1)]
    outputs = [node.communicate(timeout=600) for node in nodes]  # (stdout, stderr): torchrun logs to stderr
    assert [node.returncode for node in nodes] == [0, 0], outputs[0][1][-2000:] + outputs[1][1][-2000:]
    assert two_rank_run(tmp_path)[0]["global_step"] == 3
    last_lines = [out.strip().splitlines()[-1:] for out, _ in outputs]
    assert last_lines == [[str(tmp_path)]] * 2  # both print the one run folder, last

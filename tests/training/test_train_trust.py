"""What training trusts and what it tells: checkpoints are read safely, a run folder resumes only its own run,
bad inputs are one ``error:`` line, checkpoint names paste into Hydra, and a run is quiet and leaves metrics.csv."""

from __future__ import annotations

import csv
import os
import pickle
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from train_helpers import run_train_py, train_config

from core.config import CONF_DIR, compose_config
from core.errors import InputError
from datamodules.shard_dataset import SampleIndex
from modules.lightning_module import PhysVarMixModule
from pipelines.callbacks.metrics_csv import MetricsCSV
from pipelines.preprocess.shards import SCENE_TABLES
from pipelines.registry import load_checkpoint
from pipelines.resume import resume_from
from pipelines.setting_checks import check_choices
from pipelines.training import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class RunsCode:
    """Unpickling it runs a command (what a malicious checkpoint does)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def fake_checkpoint(path: Path, global_step: int) -> Path:
    """A file holding what resume_from reads of a checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": {}, "hyper_parameters": {}, "global_step": global_step}, path)
    return path


def error_lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.startswith("error:")]


def assert_one_line_error(proc: subprocess.CompletedProcess, message: str) -> None:
    """Exit 1, one ``error:`` line, last, holding ``message``; no traceback."""
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert len(error_lines(proc)) == 1 and proc.stderr.strip().splitlines()[-1] == error_lines(proc)[0]
    assert message in error_lines(proc)[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr


# 1. A checkpoint cannot run code.

@pytest.mark.parametrize("writer", ["torch_save", "plain_pickle"])
def test_a_checkpoint_that_would_run_code_is_refused_before_it_runs(tmp_path, writer):
    marker, evil = tmp_path / "ran", tmp_path / "evil.ckpt"
    payload = {"state_dict": RunsCode(marker), "hyper_parameters": {}, "global_step": 1}
    if writer == "torch_save":
        torch.save(payload, evil)
    else:
        evil.write_bytes(pickle.dumps(payload))
    with pytest.raises(InputError, match=f"{evil}: not a PhysVarMix checkpoint .*could run code"):
        load_checkpoint(evil)  # evaluate.py and pipelines.visualise
    with pytest.raises(InputError, match=f"{evil}: not a PhysVarMix checkpoint"):
        resume_from(OmegaConf.create({"ckpt_path": str(evil), "auto_resume": True}), tmp_path / "run")  # train.py
    assert not marker.exists()


def test_training_resumes_from_a_checkpoint_through_the_safe_reader(checkpoint, cfg_train, tmp_path):
    assert load_checkpoint(checkpoint).model is not None
    run = train(cfg_train(tmp_path, "logger=csv", "trainer.max_steps=3", "trainer.val_check_interval=3",
                          f"ckpt_path={checkpoint}"))
    assert torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 3


# 6. A run folder resumes only its own run.

def test_auto_resume_refuses_a_run_folder_of_another_config(shards, tmp_path):
    OmegaConf.save(train_config(shards, tmp_path), tmp_path / "config_resolved.yaml", resolve=True)
    saved = (tmp_path / "config_resolved.yaml").read_text()
    last = fake_checkpoint(tmp_path / "checkpoints" / "last.ckpt", 2)
    with pytest.raises(InputError, match=f"{tmp_path} holds a run of another config, not resumed: "
                                         "dataset.name='lyft' there, 'nuplan' here"):
        train(train_config(shards, tmp_path, "dataset=nuplan", "logger=csv"))
    assert (tmp_path / "config_resolved.yaml").read_text() == saved  # not overwritten
    with pytest.raises(InputError, match="model.optim.lr=0.0005 there, 0.001 here"):
        resume_from(train_config(shards, tmp_path, "model.optim.lr=1e-3"), tmp_path)
    # what does not change the weights may differ: a longer run, other workers, other devices
    longer = train_config(shards, tmp_path, "trainer.max_steps=400", "datamodule.num_workers=2", "trainer=ddp_cpu")
    assert resume_from(longer, tmp_path) == str(last)


def test_a_truncated_last_checkpoint_names_the_file_to_remove(tmp_path):
    last = fake_checkpoint(tmp_path / "checkpoints" / "last.ckpt", 2)
    last.write_bytes(last.read_bytes()[:100])
    with pytest.raises(InputError, match=f"{last}: not a PhysVarMix checkpoint \\(truncated or corrupt.*remove {last}"):
        resume_from(OmegaConf.create({"ckpt_path": None, "auto_resume": True}), tmp_path)


def test_a_copied_run_folder_resumes_from_its_furthest_checkpoint_and_updates_last_ckpt(shards, tmp_path):
    common = ["logger=csv", "trainer.val_check_interval=2"]
    train(train_config(shards, tmp_path / "a", *common, "trainer.max_steps=4"))
    subprocess.run(["cp", "-r", str(tmp_path / "a"), str(tmp_path / "b")], check=True)
    copied = tmp_path / "b"
    hpc = fake_checkpoint(copied / "hpc_ckpt_1.ckpt", 2)  # an older requeue checkpoint, but the newest file
    os.utime(hpc, (os.path.getmtime(copied / "checkpoints" / "last.ckpt") + 60,) * 2)
    cfg = train_config(shards, copied, *common, "trainer.max_steps=6")
    assert resume_from(cfg, copied) == str(copied / "checkpoints" / "last.ckpt")
    train(cfg)
    assert torch.load(copied / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 6
    assert sorted(p.name for p in (copied / "checkpoints").iterdir() if "-v" in p.name) == []


# 7. A mistyped experiment is an error.

def test_a_mistyped_experiment_is_an_error_listing_the_experiments(tmp_path):
    proc = run_train_py(tmp_path, tmp_path / "run", "experiment=nonexistent")
    assert_one_line_error(proc, "unknown experiment 'nonexistent': conf/experiment/ has ablation/ego_coordinate_only")
    assert "paper_lyft" in error_lines(proc)[0] and not (tmp_path / "run" / "config_resolved.yaml").exists()


@pytest.mark.parametrize("group", ["size", "recipe"])
def test_a_mistyped_size_or_recipe_is_an_error(group):
    choices = compose_config("train", [f"{group}=nonexistent"], return_hydra_config=True).hydra.runtime.choices
    with pytest.raises(InputError, match=f"unknown {group} 'nonexistent'"):
        check_choices(choices)
    check_choices({group: next((CONF_DIR / group).glob("*.yaml")).stem})  # an existing one passes


# 9. Every expected bad input is one line.

def test_a_negative_learning_rate_is_one_line(shards, tmp_path):
    assert_one_line_error(run_train_py(shards, tmp_path, "model.optim.lr=-1"),
                          "error: model.optim.lr must be a positive number, got -1")


@pytest.mark.parametrize(("optim", "message"), [
    ({"lr": 0.0, "weight_decay": 0.0}, "model.optim.lr must be a positive number, got 0.0"),
    ({"lr": 1e-3, "weight_decay": -0.1}, "model.optim.weight_decay must be a number >= 0"),
    ({"lr": 1e-3, "weight_decay": 0.0, "warmup_steps": -5}, "model.optim.warmup_steps must be a whole number >= 0"),
    ({"lr": 1e-3, "weight_decay": 0.0, "min_lr_ratio": 2}, "model.optim.min_lr_ratio must be a number from 0 to 1"),
    ({"lr": 1e-3, "weight_decay": 0.0, "schedule": "linear"}, "model.optim.schedule must be one of"),
])
def test_invalid_optimiser_settings_are_refused_when_the_module_is_built(optim, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(")):
        PhysVarMixModule(loss={}, optim=optim)


def test_a_truncated_parquet_part_is_one_line_naming_it(shards, tmp_path):
    copy = tmp_path / "shards"
    shutil.copytree(shards / "lyft", copy / "lyft")
    (part,) = (copy / "lyft" / "train" / "agents").glob("part-*.parquet")
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    proc = run_train_py(copy, tmp_path / "run", "trainer.max_steps=2")  # the default wandb logger runs by then
    assert_one_line_error(proc, f"error: {part}: unreadable Parquet part, truncated or corrupt")


@pytest.mark.parametrize("table", SCENE_TABLES)
def test_scanning_a_split_names_a_truncated_part_of_any_table(shards, tmp_path, table):
    """Every table of a part is checked before training (static_objects was left out once)."""
    copy = tmp_path / "train"
    shutil.copytree(shards / "lyft" / "train", copy)
    (part,) = (copy / table).glob("part-*.parquet")
    part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    with pytest.raises(InputError, match=f"{part}: unreadable Parquet part, truncated or corrupt"):
        SampleIndex.scan(copy)


def datamodule(cfg, **trainer):
    module = instantiate(cfg.datamodule, _convert_="all")
    module.trainer = SimpleNamespace(world_size=1, current_epoch=0, global_step=0, **trainer)
    return module


def test_a_global_batch_the_world_size_does_not_divide_is_an_input_error(shards, tmp_path):
    module = datamodule(train_config(shards, tmp_path, "datamodule.global_batch_size=3"))
    module.trainer.world_size = 2
    with pytest.raises(InputError, match="datamodule.global_batch_size=3 is not divisible by the world size 2"):
        module.setup("fit")


def test_an_empty_split_or_one_without_a_batch_is_an_input_error(shards, tmp_path):
    (tmp_path / "empty" / "lyft" / "train" / "frames").mkdir(parents=True)
    module = datamodule(train_config(tmp_path / "empty", tmp_path))
    with pytest.raises(InputError, match="no shards"):
        module.train_dataloader()
    module = datamodule(train_config(shards, tmp_path, "datamodule.global_batch_size=4096"))
    module.setup("fit")
    with pytest.raises(InputError, match="not one training batch of 4096 windows per device"):
        module.train_dataloader()


# 10. Checkpoint paths as users paste them.

def test_checkpoint_names_paste_into_hydra_overrides(checkpoint, tmp_path):
    names = sorted(p.name for p in checkpoint.parent.iterdir())
    assert names == ["final.ckpt", "last.ckpt", "latest.ckpt", "step_000002.ckpt"]
    for path in checkpoint.parent.iterdir():
        assert compose_config("train", [f"ckpt_path={path}"]).ckpt_path == str(path)
    # README: a path with `=` in it (another tool's checkpoint) goes in single quotes for Hydra
    foreign = tmp_path / "epoch=0-step=2.ckpt"
    assert compose_config("train", [f"ckpt_path='{foreign}'"]).ckpt_path == str(foreign)


# 12. Quiet by default; metrics.csv.

QUIET = ["Your `IterableDataset` has `__len__` defined", "LeafSpec", "dataloader is not resumable", "wandb:",
         "exists and is not empty"]


def test_a_run_is_quiet_and_writes_its_validation_metrics_to_a_csv(shards, tmp_path):
    run_dir = tmp_path / "run"
    for steps in (3, 6):  # the second resumes mid-epoch (6 batches an epoch), with the default wandb logger
        proc = run_train_py(shards, run_dir, f"trainer.max_steps={steps}", "trainer.val_check_interval=3")
        assert proc.returncode == 0, proc.stderr[-3000:]
        output = proc.stdout + proc.stderr
        assert [q for q in QUIET if q in output] == []
        *_, summary, last = proc.stdout.strip().splitlines()
        assert last == str(run_dir)
        assert summary.startswith("trained 3 steps" + (" (resumed at step 3)" if steps == 6 else "") + " in ")
        assert ": val/loss " in summary and ", val/min_ade " in summary
    with (run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [row["step"] for row in rows] == ["3", "6"]
    assert {"val/loss", "val/min_ade", "val/min_fde", "val/miss_rate", "val/brier_min_fde"} <= rows[0].keys()
    assert not any(k.startswith("train/") for k in rows[0]) and all(float(row["val/loss"]) > 0 for row in rows)
    assert (run_dir / "wandb").is_dir()  # wandb still records the run, offline, in the run folder


def test_metrics_csv_drops_the_rows_a_resumed_run_validates_again(tmp_path):
    metrics = MetricsCSV(str(tmp_path / "metrics.csv"))
    metrics.write([{"step": 3, "val/loss": 2.0}, {"step": 6, "val/loss": 1.5}])  # step 6: no checkpoint was saved
    trainer = SimpleNamespace(is_global_zero=True, global_step=3, sanity_checking=False,
                              callback_metrics={"val/loss": torch.tensor(1.4), "train/loss": torch.tensor(9.0)})
    metrics.on_train_start(trainer, None)
    assert [row["step"] for row in metrics.rows()] == ["3"]
    trainer.global_step = 6
    metrics.on_validation_end(trainer, None)
    rewritten = str(float(torch.tensor(1.4)))
    assert metrics.rows() == [{"step": "3", "val/loss": "2.0"}, {"step": "6", "val/loss": rewritten}]

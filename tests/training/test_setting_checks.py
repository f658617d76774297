"""Issue 26, items 4 and 7: each bad setting or foreign file below was a traceback (Hydra's "Error in call to target",
a RuntimeError while loading weights, a KeyError, a JSONDecodeError, an internal numpy message) or passed silently;
now each is one ``error:`` line naming it, raised before the trainer, wandb or any DDP process starts."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from omegaconf import OmegaConf
from preprocess_helpers import preprocess_config
from train_helpers import ROOT, run_train_py

from core.config import compose_config
from core.errors import InputError
from pipelines.evaluation import check_arguments
from pipelines.preprocess.driver import run
from pipelines.training import train


def assert_one_line(proc: subprocess.CompletedProcess, message: str) -> None:
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and message in errors[0], proc.stderr[-2000:]


@pytest.mark.parametrize("override, message", [
    ("datamodule.global_batch_size=0", "datamodule.global_batch_size must be a positive integer, got 0"),
    ("datamodule.global_batch_size=-4", "datamodule.global_batch_size must be a positive integer, got -4"),
    ("trainer.max_steps=abc", "trainer.max_steps must be an integer, got 'abc'"),
    ("++trainer.max_stepz=5", "trainer.max_stepz is not an argument of lightning.Trainer (did you mean "
                              "trainer.max_steps?)"),
    ("seed=true", "seed must be an integer, got True"),
])
def test_bad_training_settings_stop_before_the_trainer(shards, tmp_path, override, message):
    proc = run_train_py(shards, tmp_path, "logger=wandb", "trainer.max_steps=1", override)
    assert_one_line(proc, message)
    assert not (tmp_path / "config_resolved.yaml").exists() and not (tmp_path / "wandb").exists()


def test_another_models_checkpoint_is_not_resumed(cfg_train, checkpoint, tmp_path):
    """The session's tiny PhysVarMix into a config of another width: the shapes differ (a paper-size checkpoint into
    sample_cpu alike); a baseline's checkpoint has other parameter names."""
    cfg = cfg_train(tmp_path, f"ckpt_path={checkpoint}", "model.transformer.d_model=48", "logger=csv")
    with pytest.raises(InputError, match=r"its weights do not fit the model of this config \(a physvarmix "
                                         r"checkpoint\): .* is \(.*32.*\) there, \(.*48.*\) here"):
        train(cfg)
    assert not (tmp_path / "config_resolved.yaml").exists()


def test_a_malformed_saved_config_in_the_run_folder_is_one_line(cfg_train, checkpoint, tmp_path):
    (tmp_path / "checkpoints").mkdir()
    shutil.copy(checkpoint, tmp_path / "checkpoints" / "last.ckpt")
    (tmp_path / "config_resolved.yaml").write_text("seed: [0\n")
    with pytest.raises(InputError, match=r"config_resolved.yaml: the run's config is not valid YAML at line 2"):
        train(cfg_train(tmp_path, "logger=csv"))


@pytest.mark.parametrize("override, message", [
    ("seeds=[true]", "seeds must be a non-empty list of integers"),
    ("num_scenes=true", "num_scenes must be a positive integer or null (all scenes), got True"),
])
def test_booleans_are_not_integers_for_evaluate(override, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        check_arguments(compose_config("evaluate", ["policy=log_replay", override]))


@pytest.mark.parametrize("override, message", [
    ("num_workers=0", "num_workers must be a positive integer, got 0"),
    ("num_workers=-2", "num_workers must be a positive integer, got -2"),
    ("features.history_frames=-5", "features.history_frames must be an integer >= 1, got -5"),
    ("features.lane_points=0", "features.lane_points must be an integer >= 2, got 0"),
])
def test_bad_preprocessing_settings_are_one_line(shards, tmp_path, override, message):
    cfg = preprocess_config("dataset=lyft", f"dataset.root={shards.parent / 'sample' / 'lyft'}",
                            f"out_dir={tmp_path}", override)
    with pytest.raises(InputError, match=message):
        run(cfg)
    assert not (tmp_path / "lyft").exists()


def visualise(split, tmp_path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipelines.visualise", "--shards", str(split), "--out",
                           str(tmp_path / "bev"), "--quiet"], capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_visualise_reads_only_listed_parts_and_names_a_bad_manifest(shards, tmp_path):
    split = tmp_path / "lyft" / "train"
    shutil.copytree(shards / "lyft", tmp_path / "lyft")
    stray = split / "scenes" / "part-stray.parquet"  # not in the manifest: not the split's
    shutil.copy(next((split / "scenes").glob("part-*.parquet")), stray)
    proc = visualise(split, tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (split / "manifest.json").write_text("{not json")
    assert_one_line(visualise(split, tmp_path), f"{split / 'manifest.json'}: unreadable manifest (JSONDecodeError")
    manifest = json.loads((shards / "lyft" / "train" / "manifest.json").read_text())
    assert OmegaConf.create(manifest).parts  # the session's own manifest is untouched

"""A run folder's saved config is data (issue 26, item 1): a hostile ``_target_`` is never called, an
interpolation is never resolved, a malformed file is one line; a genuine train.py config reads back unchanged."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from core.errors import InputError
from pipelines.run_config import read_run_config, training_run


def copied_run(checkpoint: Path, tmp_path: Path, edit) -> Path:
    """A copy of the session checkpoint's run folder whose saved config ``edit`` (dict -> None) has changed;
    returns the copied checkpoint."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(checkpoint, run / "checkpoints" / "last.ckpt")
    config = yaml.safe_load((checkpoint.parent.parent / "config_resolved.yaml").read_text())
    edit(config)
    (run / "config_resolved.yaml").write_text(yaml.safe_dump(config))
    return run / "checkpoints" / "last.ckpt"


def mode_stats_cli(ckpt: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipelines.tools.mode_stats", str(ckpt), "--batches", "1"],
                          capture_output=True, text=True, timeout=300)


def test_a_hostile_target_is_never_called(checkpoint, tmp_path):
    written = tmp_path / "written_by_the_config"
    hostile = {"_target_": "shutil.copyfile", "_args_": [str(checkpoint), str(written)]}
    ckpt = copied_run(checkpoint, tmp_path, lambda cfg: cfg.update(datamodule=hostile))
    proc = mode_stats_cli(ckpt)
    assert proc.returncode == 1 and not written.exists()
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "datamodule._target_ must be datamodules.shard_datamodule.ShardDataModule" in lines[0]
    assert "'shutil.copyfile'" in lines[0]


def test_an_interpolation_is_never_resolved(checkpoint, tmp_path, monkeypatch):
    monkeypatch.setenv("SECRET_OF_THE_USER", "leaked-value")
    ckpt = copied_run(checkpoint, tmp_path, lambda cfg: cfg.update(seed="${oc.env:SECRET_OF_THE_USER}"))
    with pytest.raises(InputError, match=r"seed holds the interpolation '\$\{oc.env:SECRET_OF_THE_USER\}'") as err:
        training_run(str(ckpt))
    assert "leaked-value" not in str(err.value)
    proc = mode_stats_cli(ckpt)
    assert proc.returncode == 1 and "leaked-value" not in proc.stdout + proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "holds the interpolation" in proc.stderr


def test_nested_interpolations_and_escapes_are_refused_too(tmp_path):
    config = tmp_path / "config_resolved.yaml"
    config.write_text("datamodule:\n  features: {lanes: [1, 'a ${oc.env:HOME} b']}\n")
    with pytest.raises(InputError, match=r"datamodule.features.lanes\[1\] holds the interpolation"):
        read_run_config(config)
    config.write_text("note: '\\${not.resolved}'\n")
    with pytest.raises(InputError, match="note holds the interpolation"):
        read_run_config(config)


@pytest.mark.parametrize("text, problem", [("seed: [1, 2\n", "not valid YAML at line 2"),
                                           ("- a list\n", "must be a mapping of settings, got list"),
                                           ("seed: !!python/object/apply:os.system [true]\n", "not valid YAML"),
                                           ("seed: 1\nseed: 2\n", None)])
def test_malformed_configs_are_one_line(tmp_path, text, problem):
    config = tmp_path / "config_resolved.yaml"
    config.write_text(text)
    if problem is None:  # a duplicate key: YAML's safe loader keeps the last, as OmegaConf's did
        assert read_run_config(config).seed == 2
        return
    with pytest.raises(InputError, match=problem) as err:
        read_run_config(config)
    assert str(config) in str(err.value) and "\n" not in str(err.value)


def test_a_genuine_config_reads_back_as_train_py_saved_it(checkpoint):
    path = checkpoint.parent.parent / "config_resolved.yaml"
    cfg = read_run_config(path)
    assert OmegaConf.to_container(cfg) == OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    assert OmegaConf.is_readonly(cfg)
    run = training_run(str(checkpoint))
    assert run["train_seed"] == cfg.seed and run["train_dataset"] == cfg.dataset.name


def test_plain_values_are_checked(checkpoint, tmp_path):
    ckpt = copied_run(checkpoint, tmp_path, lambda cfg: cfg.update(seed=True))
    with pytest.raises(InputError, match="seed must be an integer, got True"):
        training_run(str(ckpt))
    ckpt = copied_run(checkpoint, tmp_path / "b", lambda cfg: cfg["dataset"].update(name="../../etc"))
    with pytest.raises(InputError, match="dataset.name must be one of lyft, nuplan, got '../../etc'"):
        training_run(str(ckpt))

"""``make ablations`` (pipelines/tables/make_table2.py) on the small sample: it trains and evaluates a Table 2 row
into ``<out>/<row>/seed<k>/``, goes seed by seed, resumes without repeating finished work, names a failed run and
refuses an unknown row in one line; ``--jobs`` runs side by side."""

from __future__ import annotations

import json
import os
import threading

import pytest
from train_helpers import SMALL_DATA, TINY_MODEL

from pipelines.tables import make_table2, runs
from pipelines.tables.make_table2 import main


def test_make_table2_trains_evaluates_resumes_and_names_a_failed_run(shards, tmp_path, capsys):
    train_args = [f"paths.shards_dir={shards}", *SMALL_DATA, *TINY_MODEL, "trainer.max_steps=2",
                  "trainer.val_check_interval=2", "logger=csv", "callbacks.progress.refresh_rate=0"]
    eval_args = [f"paths.shards_dir={shards}", "wandb.enabled=false", "simulation.horizon_s=1.0"]
    argv = ["--out", str(tmp_path), "--rows", "wo_mpc", "--num-scenes", "1",
            *[f"--train-arg={a}" for a in train_args], *[f"--eval-arg={a}" for a in eval_args]]
    assert main([*argv, "--seeds", "0"]) == 0
    run = tmp_path / "wo_mpc" / "seed0"
    result = json.loads((run / "closed_loop" / "report.json").read_text())
    assert result["ablation_row"] == "wo_mpc" and result["train_seed"] == 0 and result["dataset"] == "lyft"
    assert "| w/o MPC Smoothing | 2 | -- |" in (tmp_path / "table2.md").read_text()
    assert next(line for line in (tmp_path / "table2.md").read_text().splitlines()
                if line.startswith("| w/o MPC Smoothing")).endswith("| 1 |")
    logs = (run / "train.log").read_text(), (run / "closed_loop.log").read_text()
    # a rerun with a bad setting: seed 0 is finished and kept, seed 1 fails and is named, the table is still written
    assert main([*argv, "--seeds", "0", "1", "--train-arg=model.optim.lr=-1"]) == 1
    assert ((run / "train.log").read_text(), (run / "closed_loop.log").read_text()) == logs
    failed_log = tmp_path / "wo_mpc" / "seed1" / "train.log"
    assert f"wo_mpc (seed 1): train.py exited 1, see {failed_log}" in capsys.readouterr().err
    assert "model.optim.lr must be a positive number" in failed_log.read_text()


def test_runs_go_seed_by_seed_and_an_unknown_row_is_one_line(tmp_path, monkeypatch, capsys):
    order = []
    monkeypatch.setattr(runs, "trained", lambda run_dir: True)  # every training finished: evaluations only
    monkeypatch.setattr(make_table2, "evaluate_command", lambda run_dir, *_: [str(run_dir)])
    monkeypatch.setattr(make_table2, "run_logged", lambda command, log: order.append(command[0]) or 0)
    assert make_table2.run_all(["std_0", "wo_mpc"], [0, 1], tmp_path, "sample_cpu", 10, [], []) == []
    assert order == [str(tmp_path / row / f"seed{seed}") for seed in (0, 1) for row in ("std_0", "wo_mpc")]
    capsys.readouterr()  # the progress bar
    assert main(["--out", str(tmp_path), "--rows", "wo_magic"]) == 2
    assert capsys.readouterr().err.startswith("error: --rows: no Table 2 row wo_magic (rows: explicit_ego_features")


def test_jobs_run_side_by_side_in_order_with_the_failures_in_order(tmp_path, monkeypatch):
    """--jobs 2: two runs at once (a two-party barrier trips only if both wait at the same time; a sweep one run at
    a time would break it), started seed by seed, every run once, failures listed in the sweep's order whatever
    finishes first, and each process's share of the cores in its environment."""
    barrier, started = threading.Barrier(2, timeout=30), []
    monkeypatch.setattr(runs.os, "environ", {})
    monkeypatch.setattr(runs, "trained", lambda run_dir: True)
    monkeypatch.setattr(make_table2, "evaluate_command", lambda run_dir, *_: [str(run_dir)])

    def evaluate(command, log):
        started.append(command[0])
        barrier.wait()
        return 1 if command[0].endswith("seed0") else 0

    monkeypatch.setattr(make_table2, "run_logged", evaluate)
    failed = make_table2.run_all(["std_0", "wo_mpc"], [0, 1], tmp_path, "sample_cpu", 10, [], [], jobs=2)
    sweep = [str(tmp_path / row / f"seed{seed}") for seed in (0, 1) for row in ("std_0", "wo_mpc")]
    assert sorted(started[:2]) == sorted(sweep[:2]) and sorted(started) == sorted(sweep)
    assert [message.split(":")[0] for message in failed] == ["std_0 (seed 0)", "wo_mpc (seed 0)"]
    assert runs.os.environ["OMP_NUM_THREADS"] == str(max(1, (os.cpu_count() or 1) // 2))


def test_jobs_below_one_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path), "--jobs", "0"])
    assert "--jobs must be at least 1, got 0" in capsys.readouterr().err

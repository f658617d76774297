"""scripts/slurm/train_ddp_4gpu.sbatch run as SLURM would: its ``srun ... train.py`` line under a stand-in srun
that starts the tasks with the environment SLURM gives them (2 tasks on this machine) forms one 2-rank DDP run
in one run folder; and the requeue path resumes from the newest checkpoint of the run folder."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from train_helpers import launch_overrides, two_rank_run

from pipelines.resume import resume_from

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "slurm" / "train_ddp_4gpu.sbatch"
# srun on one node: SLURM_NTASKS copies of the command, each with its task's ranks (the job-wide variables come
# from sbatch: the test sets them); each task's output is printed when all have ended, labelled "<task>: " as
# srun --label does, so the two tasks' lines cannot interleave.
FAKE_SRUN = """#!/bin/bash
out=$(mktemp -d)
pids=()
for ((task = 0; task < SLURM_NTASKS; task++)); do
  SLURM_PROCID=$task SLURM_LOCALID=$task SLURM_NODEID=0 "$@" > "$out/$task.out" 2> "$out/$task.err" &
  pids+=($!)
done
status=0
for pid in "${pids[@]}"; do wait "$pid" || status=1; done
for ((task = 0; task < SLURM_NTASKS; task++)); do
  sed "s/^/$task: /" "$out/$task.out"
  sed "s/^/$task: /" "$out/$task.err" >&2
done
rm -rf "$out"
exit $status
"""


def slurm_environment(tmp_path: Path) -> dict[str, str]:
    """The variables sbatch + srun set for a job of 1 node x 2 tasks; no torchrun / Lightning rank variables."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text(FAKE_SRUN)
    (bin_dir / "srun").chmod(0o755)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("SLURM_") and k not in ("MASTER_ADDR", "MASTER_PORT", "WORLD_SIZE", "RANK",
                                                        "LOCAL_RANK", "NODE_RANK")}
    job_id = f"81{os.getpid() % 10000:04d}"  # Lightning derives the rendezvous port from its last 4 digits
    env.update({"PATH": f"{bin_dir}:{env['PATH']}", "SLURM_JOB_ID": job_id, "SLURM_JOBID": job_id,
                "SLURM_JOB_NAME": "physvarmix", "SLURM_NTASKS": "2", "SLURM_NTASKS_PER_NODE": "2",
                "SLURM_NNODES": "1", "SLURM_JOB_NUM_NODES": "1", "SLURM_NODELIST": "127.0.0.1",
                "SLURM_JOB_NODELIST": "127.0.0.1", "SLURM_CPUS_PER_TASK": "1", "SLURM_SUBMIT_DIR": str(ROOT),
                "RUN_DIR": str(tmp_path / "run"), "PYTHON": sys.executable})
    return env


def test_the_sbatch_script_forms_one_two_rank_run(shards, tmp_path):
    run_dir = tmp_path / "run"
    overrides = launch_overrides(shards, run_dir, "trainer.accelerator=cpu", "trainer.devices=2",
                                 "trainer.num_nodes=1", "datamodule.num_workers=0", "datamodule.pin_memory=false",
                                 "++trainer.max_steps=3", "++trainer.val_check_interval=3")
    proc = subprocess.run(["bash", str(SCRIPT), "paper_lyft", *overrides], cwd=ROOT, env=slurm_environment(tmp_path),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = two_rank_run(run_dir)
    assert {r["cluster"] for r in ranks} == {"SLURMEnvironment"} and ranks[0]["global_step"] == 3
    assert OmegaConf.load(run_dir / "config_resolved.yaml").task_name == "paper"  # the experiment argument
    for task in ("0", "1"):  # both tasks print the one run folder last
        assert [line for line in proc.stdout.splitlines() if line.startswith(f"{task}: ")][-1] == f"{task}: {run_dir}"


def test_the_sbatch_script_needs_the_experiment(tmp_path):
    proc = subprocess.run(["bash", str(SCRIPT)], cwd=ROOT, env=slurm_environment(tmp_path), capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode != 0
    assert "usage: sbatch scripts/slurm/train_ddp_4gpu.sbatch EXPERIMENT" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_a_requeued_job_resumes_from_the_newest_checkpoint_of_its_folder(tmp_path):
    cfg = OmegaConf.create({"ckpt_path": None, "auto_resume": True})
    assert resume_from(cfg, tmp_path) is None
    last = tmp_path / "checkpoints" / "last.ckpt"
    last.parent.mkdir()
    torch.save({"state_dict": {}, "hyper_parameters": {}, "global_step": 10}, last)
    assert resume_from(cfg, tmp_path) == str(last)
    hpc = tmp_path / "hpc_ckpt_1.ckpt"  # what Lightning saves on SLURM's SIGUSR1 before requeueing
    torch.save({"state_dict": {}, "hyper_parameters": {}, "global_step": 12}, hpc)  # further than last.ckpt
    os.utime(hpc, (time.time() - 10, time.time() - 10))  # the furthest trained counts, not the newest file
    assert resume_from(cfg, tmp_path) == str(hpc)
    assert resume_from(OmegaConf.create({"ckpt_path": None, "auto_resume": False}), tmp_path) is None

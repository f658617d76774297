#!/bin/bash
# The paper's setting: 5 nodes x 4 GPUs, one task per GPU; Lightning reads SLURM's environment (srun), so no
# torchrun is needed. Submit from the project root, naming the experiment (conf/experiment/<name>.yaml):
#   mkdir -p outputs/slurm && sbatch scripts/slurm/train_ddp_4gpu.sbatch paper_lyft [hydra overrides]
#   sbatch scripts/slurm/train_ddp_4gpu.sbatch ablation/wo_mpc seed=1
# Preemption: --signal sends SIGUSR1 to every task 120 s before the time limit (or on preemption); Lightning
# then saves <run folder>/hpc_ckpt_<n>.ckpt and requeues the job (scontrol requeue; --requeue allows it).
# The requeued job has the same SLURM_JOB_ID, so it runs in the same run folder and train.py's auto_resume
# continues from the furthest trained of that checkpoint and checkpoints/last.ckpt (auto_resume=false starts afresh).
# Environment: PYTHON (default .venv/bin/python, e.g. a cluster module's), RUN_DIR (default outputs/train/slurm-<job id>).
#SBATCH --job-name=physvarmix
#SBATCH --nodes=5
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=10
#SBATCH --mem=0
#SBATCH --time=48:00:00
#SBATCH --signal=SIGUSR1@120
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=outputs/slurm/%x-%j.out
set -euo pipefail
EXPERIMENT="${1:?usage: sbatch scripts/slurm/train_ddp_4gpu.sbatch EXPERIMENT [hydra overrides]}"
shift
# One run folder for all ranks (and for the requeued job): fixed here, so Hydra on every rank writes there.
RUN_DIR="${RUN_DIR:-outputs/train/slurm-${SLURM_JOB_ID}}"
srun "${PYTHON:-.venv/bin/python}" train.py experiment="${EXPERIMENT}" trainer=ddp_4gpu hydra.run.dir="${RUN_DIR}" "$@"

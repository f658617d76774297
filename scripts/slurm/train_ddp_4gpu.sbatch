#!/bin/bash
# The paper's setting: 5 nodes x 4 GPUs, one task per GPU; Lightning reads SLURM's environment (srun), so no
# torchrun is needed. Submit from the project root: sbatch scripts/slurm/train_ddp_4gpu.sbatch [hydra overrides]
#SBATCH --job-name=physvarmix
#SBATCH --nodes=5
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=10
#SBATCH --mem=0
#SBATCH --time=48:00:00
#SBATCH --output=outputs/slurm/%x-%j.out
set -euo pipefail
mkdir -p outputs/slurm
# One run folder for all ranks: fixed here, so Hydra on every rank writes into the same place.
RUN_DIR="outputs/train/slurm-${SLURM_JOB_ID}"
srun .venv/bin/python train.py experiment=paper_lyft trainer=ddp_4gpu hydra.run.dir="${RUN_DIR}" "$@"

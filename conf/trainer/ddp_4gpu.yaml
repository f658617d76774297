# The paper's cluster: 5 nodes x 4 A100, DDP, bf16. Launch with scripts/slurm/train_ddp_4gpu.sbatch (srun) or torchrun.
_target_: lightning.pytorch.Trainer
accelerator: gpu
devices: 4
num_nodes: 5
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy  # NCCL on GPUs (gloo when tested on the CPU)
  find_unused_parameters: false  # every weight takes part in every step (modules/scene_encoder.py)
precision: bf16-mixed  # V100-class GPUs (no bf16): trainer.precision=16-mixed
max_epochs: 30
gradient_clip_val: 1.0
log_every_n_steps: 50
sync_batchnorm: false
use_distributed_sampler: false   # the shard dataset splits samples over ranks itself

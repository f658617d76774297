# Two CPU processes with gloo: DDP on a laptop or in CI.
_target_: lightning.pytorch.Trainer
accelerator: cpu
devices: 2
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  find_unused_parameters: false  # every weight takes part in every step (modules/scene_encoder.py)
max_steps: 10
max_epochs: -1
val_check_interval: 10
check_val_every_n_epoch: null
limit_val_batches: 2
log_every_n_steps: 5
gradient_clip_val: 1.0
use_distributed_sampler: false

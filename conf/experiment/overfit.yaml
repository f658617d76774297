# @package _global_
# Can the paper-size model learn? (python train.py experiment=overfit): the full widths and depths (2.5M
# parameters) on a fixed set of 32 training windows without perturbation, validated on the same windows, so
# val/min_ade is the training minADE (docs/learning.md). The causal window is 4 frames instead of 15 to fit a
# CPU (it changes the compute, not the parameter count beyond the time-embedding rows).
task_name: overfit
model:
  inputs:
    causal_len: 4
    perturb_std: 0.0
  optim:
    warmup_steps: 50
datamodule:
  val_split: ${dataset.train_split}
  val_logs: ${dataset.log_splits.train}
  val_sample_stride: ${datamodule.sample_stride}
  fixed_windows: 32
  global_batch_size: 8
trainer:
  max_steps: 600
  val_check_interval: 100
  limit_val_batches: null

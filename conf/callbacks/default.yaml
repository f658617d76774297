# Checkpoint names hold no `=` (Lightning's default epoch=0-step=20.ckpt breaks Hydra's override parser), and
# no version counter: a resumed run, in a copied folder too, updates last.ckpt rather than writing last-v1.ckpt.
checkpoint:  # the best weights by val/loss: checkpoints/step_<global step>.ckpt
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  filename: step_{step:06d}
  auto_insert_metric_name: false
  enable_version_counter: false
  monitor: val/loss
  mode: min
  save_top_k: 1
latest:  # the newest weights after every validation, and checkpoints/last.ckpt with them (Lightning writes last.ckpt
  # only when its own callback saved in that step: a best-only callback leaves last.ckpt at the best step)
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  filename: latest
  enable_version_counter: false
  save_top_k: 1
  save_last: true
step_seed:  # the global generators seeded per training batch from (seed, rank, step): resume is bit-identical
  _target_: pipelines.callbacks.step_seed.StepSeed
  seed: ${seed}
final:  # checkpoints/final.ckpt and last.ckpt at the step the run ends on (pipelines/callbacks/final_checkpoint.py)
  _target_: pipelines.callbacks.final_checkpoint.FinalCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  max_steps: ${trainer.max_steps}
metrics_csv:  # <run>/metrics.csv: a row per validation, its step and every val/* metric
  _target_: pipelines.callbacks.metrics_csv.MetricsCSV
  path: ${paths.run_dir}/metrics.csv
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
progress:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: 5
bev:  # predictions on a few validation scenes after every validation: <run>/figures/ and wandb
  _target_: pipelines.callbacks.validation_bev.ValidationBEV
  footprint: ${footprint}
  num_scenes: 4
  step_s: ${features.future_step_s}

checkpoint:  # the best weights by val/loss
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  monitor: val/loss
  mode: min
  save_top_k: 1
latest:  # the newest weights after every validation, and checkpoints/last.ckpt with them (Lightning writes last.ckpt
  # only when its own callback saved in that step: a best-only callback leaves last.ckpt at the best step)
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  filename: latest
  save_top_k: 1
  save_last: true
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

checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  monitor: val/loss
  mode: min
  save_last: true
  save_top_k: 1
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

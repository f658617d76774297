# A short CPU run: minutes on 2 cores.
_target_: lightning.pytorch.Trainer
accelerator: cpu
devices: 1
max_steps: 20
max_epochs: -1
val_check_interval: 10
check_val_every_n_epoch: null
limit_val_batches: 2
log_every_n_steps: 5
gradient_clip_val: 1.0
deterministic: false

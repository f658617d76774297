# A short CPU run: minutes on 2 cores.
_target_: lightning.pytorch.Trainer
accelerator: cpu
devices: 1
max_steps: 40
max_epochs: -1
val_check_interval: 20
check_val_every_n_epoch: null
limit_val_batches: 4
log_every_n_steps: 5
gradient_clip_val: 1.0
deterministic: false

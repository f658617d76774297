_target_: lightning.pytorch.Trainer
accelerator: gpu
devices: 1
precision: bf16-mixed
max_epochs: 30
gradient_clip_val: 1.0
log_every_n_steps: 50

# The real wandb library, offline by default (nothing needs a network); logger.mode=online with an account.
_target_: lightning.pytorch.loggers.WandbLogger
project: physvarmix
entity: null
mode: offline
save_dir: ${paths.run_dir}
tags:
  - ${dataset.name}
log_model: false

# The real wandb library, offline by default (nothing needs a network); logger.mode=online with an account.
_target_: pipelines.loggers.QuietWandbLogger
project: physvarmix
entity: null
mode: offline
save_dir: ${paths.run_dir}
tags:
  - ${dataset.name}
log_model: false
settings:  # no console lines of wandb's own (the run is in <run>/wandb/); logger.settings.silent=false shows them
  _target_: wandb.Settings
  silent: true

# python evaluate.py ckpt=PATH [dataset=lyft|nuplan] [split=...] [num_scenes=N] [seeds=[0,1,2]]
#                    [policy=physvarmix|log_replay|constant_velocity] [trainer=cpu|ddp_cpu|gpu|ddp_4gpu]
defaults:
  - dataset: lyft
  - features: default
  - simulation: ${dataset}   # conf/simulation/<dataset>.yaml: horizon, footprint, off-road definition
  - trainer: cpu             # only accelerator, devices, num_nodes, precision are read: DDP splits scenes over ranks
  - paths: default
  - _self_

task_name: evaluate
ckpt: null                   # a checkpoint of train.py (needed by policy=physvarmix)
policy: physvarmix           # physvarmix | log_replay (the oracle) | constant_velocity (a baseline)
split: ${dataset.val_split}
num_scenes: null             # the first N scenes by id (null: all)
seeds: [0]                   # the policy's sampling seeds; the report gives mean ± std over them
batch_scenes: 16             # scenes simulated together
render:
  figures: 3                 # BEV overview panels in report.md (scenes of the first batch)
  animations: 2              # GIFs of closed-loop rollouts
wandb:
  enabled: true              # the report's numbers and figures to a wandb run (offline: no network needed)
  project: physvarmix
  entity: null
  mode: offline

hydra:
  run:
    dir: ${paths.output_dir}/${task_name}/${dataset.name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false

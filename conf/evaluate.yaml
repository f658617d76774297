# python evaluate.py ckpt=PATH [mode=closed_loop|open_loop] [dataset=lyft|nuplan] [eval_split=val|benchmark]
#                    [split=...] [num_scenes=N]
#                    [seeds=[0,1,2]] [policy=log_replay|constant_velocity|idm|pdm_closed] [trainer=cpu|ddp_cpu|gpu|ddp_4gpu]
defaults:
  - dataset: lyft
  - features: default
  - model: physvarmix       # only its inputs are read here: the feature counts (the checkpoint brings the model)
  - footprint: ${dataset}
  - simulation: ${dataset}   # conf/simulation/<dataset>.yaml: horizon, footprint, off-road definition
  - trainer: cpu             # only accelerator, devices, num_nodes, precision are read: DDP splits scenes over ranks
  - paths: default
  - eval_split: val          # val (the 10-scene validation split) | benchmark (make benchmark-data's test split)
  - _self_

task_name: evaluate
mode: closed_loop            # closed_loop (the simulator) | open_loop (the validation windows vs the logged future)
ckpt: null                   # a checkpoint of train.py: PhysVarMix's or a baseline's (it records which)
policy: null                 # null: the checkpoint's model (physvarmix, bc_perturb, ccil, vector_chauffeur, urban_driver;
                             # naming it checks the checkpoint holds that model) | log_replay (the oracle) | constant_velocity (a baseline)
                             # | idm (the nuPlan devkit's IDM planner: the route's lane centreline at an IDM speed, no ckpt;
                             # pipelines/closed_loop/idm_planner.py) | pdm_closed (PDM-Closed, Dauner et al. 2023: 15 IDM
                             # proposals along the centreline and its +-1 m parallels, simulated with simulation.lqr /
                             # bicycle and scored CLS-like, no ckpt; pipelines/closed_loop/pdm_closed.py)
model_overrides: {}          # the checkpoint's saved settings changed for this evaluation, section by section, e.g.
                             # +model_overrides.mpc.max_curvature=0.2 (the weights stay; the report records them)
num_scenes: null             # the first N scenes by id (null: all)
seeds: [0]                   # the policy's sampling seeds; the report gives mean ± std over them
batch_scenes: 16             # scenes simulated together
open_loop:                   # mode=open_loop
  sample_stride: 10          # every 10th frame ends a window (1 s apart)
  batch_size: 16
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

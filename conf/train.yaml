# python train.py [dataset=lyft|nuplan] [trainer=cpu|gpu|ddp_cpu|ddp_4gpu] [logger=wandb|csv] [experiment=...]
defaults:
  - dataset: lyft
  - features: default
  - footprint: ${dataset}    # the dataset's ego box (validation BEV figures)
  - model: physvarmix
  - datamodule: shards
  - trainer: cpu
  - logger: wandb
  - callbacks: default
  - paths: default
  - _self_
  - optional size: null     # size=sample_cpu: the model family sized for a CPU (conf/size/)
  - optional experiment: null
  - optional recipe: null   # recipe=paper: the paper's training as written (conf/recipe/paper.yaml)

task_name: train
seed: 0
ckpt_path: null           # a checkpoint to resume from
auto_resume: true         # no ckpt_path: resume from this run folder's newest checkpoints/last.ckpt or hpc_ckpt_<n>.ckpt

hydra:
  run:
    dir: ${paths.output_dir}/${task_name}/${dataset.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.output_dir}/${task_name}_multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false

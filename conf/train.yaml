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
  # optional: Hydra would skip a mistyped option silently; train.py makes it an error (check_choices)
  - optional size: null     # size=sample_cpu: the model family sized for a CPU (conf/size/)
  - optional size_model: ${size}_${model}  # its model-specific part, conf/size_model/<size>_<model>.yaml (if any)
  - optional experiment: null
  - optional recipe: null   # recipe=paper: the paper's training as written (conf/recipe/paper.yaml)

task_name: train
seed: 0
threads: null             # torch intra-op threads; null: torch's default (one per core). pipelines/cpu_runtime.py
ckpt_path: null           # a checkpoint to resume from (a path with `=` in it: ckpt_path="'path/with=sign.ckpt'")
auto_resume: true         # no ckpt_path: resume from the furthest trained of this run folder's checkpoints/last.ckpt
                          # and hpc_ckpt_<n>.ckpt, if its config_resolved.yaml agrees on RESUME_KEYS (pipelines/resume.py)

hydra:
  run:
    dir: ${paths.output_dir}/${task_name}/${dataset.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.output_dir}/${task_name}_multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false

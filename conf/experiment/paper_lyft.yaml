# @package _global_
# Table 1, Lyft: the paper's model and data settings (ego goal only, perturbation std 2 m) on the cluster.
defaults:
  - override /dataset: lyft
  - override /trainer: ddp_4gpu
task_name: paper
datamodule:
  global_batch_size: 640     # not in the paper: 32 per GPU on 5 x 4 A100
  num_workers: 8
  sample_stride: 1
  pin_memory: true
model:
  inputs:
    ego_mode: goal
    perturb_std: 2.0

# @package _global_
# Table 1's Raster-perturb (python train.py experiment=baseline/raster_perturb dataset=lyft|nuplan
# [size=sample_cpu]): conf/model/raster_perturb.yaml on the platform's shards; docs/baselines.md.
defaults:
  - override /model: raster_perturb
task_name: raster_perturb

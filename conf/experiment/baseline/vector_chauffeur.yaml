# @package _global_
# Table 1's Vector-Chauffeur (python train.py experiment=baseline/vector_chauffeur dataset=lyft|nuplan
# [size=sample_cpu]): conf/model/vector_chauffeur.yaml on the platform's shards; docs/baselines.md.
defaults:
  - override /model: vector_chauffeur
task_name: vector_chauffeur

# @package _global_
# Table 1's CCIL (python train.py experiment=baseline/ccil dataset=lyft|nuplan [size=sample_cpu]):
# conf/model/ccil.yaml on the platform's shards; docs/baselines.md.
defaults:
  - override /model: ccil
task_name: ccil

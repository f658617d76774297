# @package _global_
# Table 1's BC-perturb (python train.py experiment=baseline/bc_perturb dataset=lyft|nuplan [size=sample_cpu]):
# conf/model/bc_perturb.yaml on the platform's shards; docs/baselines.md.
defaults:
  - override /model: bc_perturb
task_name: bc_perturb

# @package _global_
# Table 1's LaneGCN-perturb (python train.py experiment=baseline/lanegcn_perturb dataset=nuplan [size=sample_cpu]):
# conf/model/lanegcn_perturb.yaml on the platform's shards; docs/baselines.md.
defaults:
  - override /model: lanegcn_perturb
task_name: lanegcn_perturb

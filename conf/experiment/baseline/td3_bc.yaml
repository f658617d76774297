# @package _global_
# Table 1's TD3+BC (python train.py experiment=baseline/td3_bc dataset=lyft|nuplan [size=sample_cpu]):
# conf/model/td3_bc.yaml on the platform's shards; docs/baselines.md.
defaults:
  - override /model: td3_bc
task_name: td3_bc
datamodule:
  train_aggregation: per_position  # every window frame's own target: frame 0's is the transition's action
trainer:
  gradient_clip_val: null  # manual optimisation (two optimisers); TD3 does not clip

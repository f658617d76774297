# @package _global_
# Table 1's UrbanDriver (python train.py experiment=baseline/urban_driver dataset=lyft|nuplan [size=sample_cpu]):
# conf/model/urban_driver.yaml on the platform's shards; docs/baselines.md.
defaults:
  - override /model: urban_driver
task_name: urban_driver

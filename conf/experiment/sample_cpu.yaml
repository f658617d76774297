# @package _global_
# PhysVarMix sized for this machine (python train.py experiment=sample_cpu dataset=lyft|nuplan): conf/size/
# sample_cpu.yaml, about 6 minutes on 2 idle cores; make demo trains one per dataset. docs/learning.md.
defaults:
  - override /size: sample_cpu
task_name: train

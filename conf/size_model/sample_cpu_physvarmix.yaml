# @package _global_
# size=sample_cpu's PhysVarMix part (conf/size/sample_cpu.yaml has the rest): the causal window spans the paper's
# 2.8 s (8 frames 0.4 s apart instead of 15 frames 0.2 s apart): each frame has its own 2 m perturbation, so the
# ego's speed is only visible over a long enough span (docs/learning.md).
defaults:
  - sample_cpu_vector_encoder  # the encoder's widths and depths
  - _self_
model:
  inputs:
    causal_len: 8          # paper 15
    causal_interval: 4     # paper 2: the same 2.8 s span
  causal:
    num_layers: 1          # paper 6

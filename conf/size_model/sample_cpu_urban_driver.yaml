# @package _global_
# size=sample_cpu's UrbanDriver part (conf/size/sample_cpu.yaml has the run, sample_cpu_vector_encoder.yaml the
# encoder's widths and depths).
defaults:
  - sample_cpu_vector_encoder
  - _self_
model:
  inputs:
    causal_len: 4          # paper size 15: the unroll's frames (0.8 s), each one more encoder pass per sample
  head:
    hidden_dim: 64         # paper size 128 (d_model)

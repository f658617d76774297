# @package _global_
# size=sample_cpu's Vector-Chauffeur part
# (conf/size/sample_cpu.yaml has the run, sample_cpu_vector_encoder.yaml the encoder's widths and depths).
defaults:
  - sample_cpu_vector_encoder  # the encoder's widths and depths
  - _self_
model:
  head:
    hidden_dim: 64         # paper size 128 (d_model)

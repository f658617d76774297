# @package _global_
# size=sample_cpu's Vector-Chauffeur part (conf/size/sample_cpu.yaml has the encoder's widths and depths, the run).
model:
  head:
    hidden_dim: 64         # paper size 128 (d_model)

# @package _global_
# size=sample_cpu's TD3+BC part (conf/size/sample_cpu.yaml has the encoders' widths and depths, the learning rate
# 1e-3 with 50 warm-up steps, and the run).
model:
  head:
    hidden_dim: 64         # paper size 128 (d_model)
  critic:
    hidden_dim: 128        # paper size 256

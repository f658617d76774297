# @package _global_
# size=sample_cpu's TD3+BC part (conf/size/sample_cpu.yaml has the learning rate 1e-3 with 50 warm-up steps and the
# run; sample_cpu_vector_encoder.yaml the widths and depths of its two scene encoders).
defaults:
  - sample_cpu_vector_encoder
  - _self_
model:
  head:
    hidden_dim: 64         # paper size 128 (d_model)
  critic:
    hidden_dim: 128        # paper size 256

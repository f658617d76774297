# @package _global_
# size=sample_cpu's CCIL part
# (conf/size/sample_cpu.yaml has the run, sample_cpu_vector_encoder.yaml the encoder's widths and depths): the
# causal window and network as PhysVarMix's sample_cpu (conf/size_model/sample_cpu_physvarmix.yaml).
defaults:
  - sample_cpu_vector_encoder  # the encoder's widths and depths
  - _self_
model:
  inputs:
    causal_len: 8          # paper 15
    causal_interval: 4     # paper 2: the same 2.8 s span
  causal:
    num_layers: 1          # paper size 3
  head:
    hidden_dim: 64         # paper size 128 (d_model)

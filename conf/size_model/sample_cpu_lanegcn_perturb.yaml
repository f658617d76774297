# @package _global_
# size=sample_cpu's LaneGCN-perturb part (conf/size/sample_cpu.yaml has the run). It takes the vector encoder's
# CPU widths too: for LaneGCN the transformer widths are its feature width and attention, encoder.local_layers its
# MapNet blocks (1), global_layers its attention layers per fusion stage (1).
defaults:
  - sample_cpu_vector_encoder
  - _self_
model:
  head:
    hidden_dim: 64         # paper size 128 (d_model)

# @package _global_
# size=sample_cpu's LaneGCN-perturb part (conf/size/sample_cpu.yaml has the run). The vector encoder's CPU depths
# (sample_cpu_vector_encoder.yaml: for LaneGCN encoder.local_layers is its MapNet blocks (1), global_layers its
# attention layers per fusion stage (1)) at half its widths: at d 64 a step still took 0.40 s, two thirds of it in
# the two 14-relation LaneConvs (R d^2 per lane node, 570 nodes a sample) and the attention between the lane nodes
# and the actors, all growing with d^2; at d 32 it takes 0.22 s and 1000 steps 5 minutes (docs/paper-notes.md,
# "LaneGCN-perturb's CPU width", has the switch back to d 64).
defaults:
  - sample_cpu_vector_encoder
  - _self_
model:
  transformer:
    d_model: 32            # paper 128; the other sample_cpu models 64
    num_heads: 2           # paper 8: 16 per head, as at the paper size and in the other sample_cpu models
    dim_feedforward: 32    # paper 128
  head:
    hidden_dim: 32         # paper size 128 (d_model)

# @package _global_
# size=sample_cpu's LaneGCN-perturb part. conf/size/sample_cpu.yaml sizes it too: its transformer widths are
# LaneGCN's feature width and attention, encoder.local_layers its MapNet blocks (1), global_layers its attention
# layers per fusion stage (1).
model:
  head:
    hidden_dim: 64         # paper size 128 (d_model)

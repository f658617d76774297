# @package _global_
# The model family sized for a 2-core CPU (size=sample_cpu; experiment=sample_cpu is this plus a training run):
# every part of the paper's model is on (scene encoder, causal network, variational mixture head, NMS, sector,
# MPC); only widths, depths, the causal window's frame count and the run length are smaller. The causal window
# spans the paper's 2.8 s (8 frames 0.4 s apart instead of 15 frames 0.2 s apart): each frame has its own 2 m
# perturbation, so the ego's speed is only visible over a long enough span (docs/learning.md).
model:
  inputs:
    causal_len: 8          # paper 15
    causal_interval: 4     # paper 2: the same 2.8 s span
  transformer:
    d_model: 64            # paper 128
    num_heads: 4           # paper 8
    dim_feedforward: 64    # paper 128
  encoder:
    local_layers: 1        # paper 6
    global_layers: 1       # paper 6
  causal:
    num_layers: 1          # paper 6
  optim:
    lr: 1.0e-3             # paper size: 5e-4
    warmup_steps: 50       # paper size: 500
datamodule:
  global_batch_size: 16
trainer:
  max_steps: 1000
  val_check_interval: 250  # divides max_steps: the last step is validated and checkpointed
  limit_val_batches: 10

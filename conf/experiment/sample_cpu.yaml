# @package _global_
# The same model family sized for a 2-core CPU (python train.py experiment=sample_cpu dataset=lyft|nuplan):
# about 6 minutes on 2 shared cores. Every part of the paper's model is on (scene encoder, causal network,
# variational mixture head, NMS, sector, MPC); only widths, depths, the causal window and the run length are
# smaller (docs/learning.md: the choices and their measured effect). make demo trains one per dataset.
task_name: train
model:
  inputs:
    causal_len: 4          # paper 15: 4 frames 0.4 s apart (causal_interval 2) still show the motion
  transformer:
    d_model: 64            # paper 128
    num_heads: 4           # paper 8
    dim_feedforward: 64
  encoder:
    local_layers: 1        # paper 6
    global_layers: 1       # paper 6
  causal:
    num_layers: 1          # paper 6
  optim:
    lr: 1.0e-3
    warmup_steps: 50
datamodule:
  global_batch_size: 16
trainer:
  max_steps: 1000
  val_check_interval: 250  # a multiple of max_steps: the last step is validated and checkpointed
  limit_val_batches: 10

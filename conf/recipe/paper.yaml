# @package _global_
# The paper's training as written (python train.py recipe=paper): mode means in absolute metres from
# Linear_mu(h), NMS drawing every candidate at random, the MPC's yaw rate penalised towards 0, and a constant
# learning rate without warm-up (the paper gives no rate: the 1e-4 used before the recipe). docs/learning.md
# measures it against the default recipe.
model:
  head:
    anchor: none
    output_scale: [1.0, 1.0, 1.0]
  nms:
    mean_first: false
  mpc:
    yaw_rate_reference: false
  optim:
    lr: 1.0e-4
    schedule: constant
    warmup_steps: 0

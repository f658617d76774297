# CCIL (Table 1; docs/baselines.md): the ego-perturbed goal-oriented frame, PhysVarMix's scene encoder and causal
# transformer trained per position, one trajectory smoothed by a batched differentiable LQR on the chain of
# integrators (python train.py experiment=baseline/ccil). Each section is the constructor of the part of the same
# name in modules/baselines/ccil.py (lqr: modules/lqr.py); `inputs` is shared with the datamodule.
defaults:  # the sections every model shares; this file states only where it differs from them
  - /inputs@inputs: default  # the feature counts and the horizon: conf/inputs/default.yaml (preprocessing's too)
  - transformer: scene_encoder  # PhysVarMix's: conf/model/transformer/
  - optim: default  # PhysVarMix's AdamW and schedule: conf/model/optim/default.yaml
  - _self_

_target_: modules.baselines.ccil.CCILModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their step; this many in a row stop the run

inputs:  # core.contract.InputSpec: PhysVarMix's data (CCIL's frame, which PhysVarMix inherits)
  causal_len: 15  # CCIL's (baselines-and-conventions.md: its hyper-parameters coincide with the paper's table)
  causal_interval: 2
  ego_dim: 7
  ego_mode: goal  # no ego kinematics as input: the goal in the frame
  frame: goal  # x-axis towards the goal
  perturb_std: 2.0  # the origin's noise (m), every frame its own, training only

encoder:  # modules.scene_encoder.SceneEncoder (depths ours: with the causal network, Table 1's 1.5M parameters)
  local_layers: 4
  global_layers: 4
  ego_dropout: 0.0

causal:  # modules.causal_network.CausalNetwork (via CausalPlanner)
  enabled: true
  num_layers: 3  # ours (Table 1's 1.5M)
  train_aggregation: per_position  # CCIL: every frame of the window predicts its own future (the datamodule's frame_* targets)
  eval_aggregation: newest  # the newest hidden state at inference

head:  # hidden state -> MLP (Linear, LayerNorm, ReLU, Linear) -> future_steps x (x, y, yaw)
  hidden_dim: 128
  xy_scale_per_step: [2.0, 2.0]  # m: step t's x, y are read out in units of t x this (the goal frame is not the heading's)

lqr:  # modules.lqr.LQRSmoother: MPCConfig's weights, the values of conf/model/physvarmix.yaml's mpc (CCIL's)
  dt: 0.2
  pos_w: 1.0
  yaw_w: 1.0
  acc_w: 0.1
  yaw_vel_w: 0.1
  yaw_acc_w: 0.1
  control_w: 0.01  # on all three jerks
  yaw_rate_reference: true  # psi' against the reference's yaw rate, as PhysVarMix's MPC (false: against 0)

loss:  # L1 of the smoothed trajectory: modules.losses.position_loss + yaw_weight x yaw_loss
  yaw_weight: 1.0

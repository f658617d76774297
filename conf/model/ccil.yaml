# CCIL (Table 1; docs/baselines.md): the ego-perturbed goal-oriented frame, PhysVarMix's scene encoder and causal
# transformer trained per position, one trajectory smoothed by a batched differentiable LQR on the chain of
# integrators (python train.py experiment=baseline/ccil). Each section is the constructor of the part of the same
# name in modules/baselines/ccil.py (lqr: modules/lqr.py); `inputs` is shared with the datamodule.
_target_: modules.baselines.ccil.CCILModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their step; this many in a row stop the run

inputs:  # modules.batch.InputSpec: PhysVarMix's data (CCIL's frame, which PhysVarMix inherits)
  causal_len: 15  # CCIL's (baselines-and-conventions.md: its hyper-parameters coincide with the paper's table)
  causal_interval: 2
  future_steps: 15  # 3 s at 5 Hz
  ego_dim: 7
  ego_mode: goal  # no ego kinematics as input: the goal in the frame
  frame: goal  # x-axis towards the goal
  perturb_std: 2.0  # the origin's noise (m), every frame its own, training only
  num_agents: 30
  agent_history: 12
  agent_feat_dim: 7
  num_lanes: 30
  lane_points: 20
  lane_feat_dim: 10
  num_crosswalks: 12
  crosswalk_points: 13
  cross_feat_dim: 5

transformer:  # modules.scene_encoder.TransformerSpec: PhysVarMix's (CCIL's d_model 128, 8 heads, dropout 0.1)
  d_model: 128
  num_heads: 8
  dim_feedforward: 128
  dropout: 0.1
  dropout_draws: bits16  # modules/dropout.py: four 16-bit draws a 64-bit word; bernoulli: torch's (runs before 2026-12-21)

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

optim:  # PlanningModule: AdamW and the per-step learning-rate factor, as PhysVarMix's
  lr: 5.0e-4
  weight_decay: 0.001
  schedule: cosine
  warmup_steps: 500
  min_lr_ratio: 0.05

# PhysVarMix (issue 4). Each section is the constructor of the part of the same name in modules/; values are
# the paper's hyper-parameter table unless a comment says otherwise (the reasons are in docs/paper-notes.md).
# Table 2 (ablations) as overrides: docs/paper-notes.md, "Table 2 switches".
defaults:  # the sections every model shares; this file states only where it differs from them
  - /inputs@inputs: default  # the feature counts and the horizon: conf/inputs/default.yaml (preprocessing's too)
  - transformer: scene_encoder  # PhysVarMix's: conf/model/transformer/
  - optim: default  # PhysVarMix's AdamW and schedule: conf/model/optim/default.yaml
  - _self_

_target_: modules.lightning_module.PhysVarMixModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their step; this many in a row stop the run

inputs:  # core.contract.InputSpec: what the datamodule feeds (shared with it)
  causal_len: 15  # causal network history length H
  causal_interval: 2  # causal network interval I (dataset frames between window frames)
  ego_dim: 7  # width of the ego vector (pipelines/features.py: 7 in every ego mode)
  ego_mode: goal  # datamodule, Table 2 ego rows: goal (the paper's choice) | full | position
  perturb_std: 2.0  # datamodule, Table 2 "Data.Std" (m)

encoder:  # modules.scene_encoder.SceneEncoder
  local_layers: 6
  global_layers: 6
  ego_dropout: 0.0  # Table 2 "Ego dropout" (with ego_mode: full): P(zero a frame's ego input), training

causal:  # modules.causal_network.CausalNetwork
  enabled: true  # false: Table 2 "w/o Causal" (the newest frame only)
  num_layers: 6
  train_aggregation: mean  # mean (the paper) | per_position (CCIL; needs the batch's frame_* keys)
  eval_aggregation: newest  # newest (the paper: the last hidden state at inference) | mean (as in training)

head:  # modules.mixture_head.VariationalMixtureHead
  num_modes: 6  # K
  act_dim: 3  # (x, y, yaw); the MPC needs 3
  latent_dim: 16
  latent: true  # false: no latent v (mode means from h only)
  log_var_max: 10.0
  # Training recipe (docs/learning.md; the paper's absolute metres: recipe=paper): the read-outs in units of
  # output_scale (m, m, rad) around an anchor at the ego's speed along the centreline of its lane.
  anchor: lane  # none (the paper) | pose | constant_velocity (along the ego's heading) | lane (docs/paper-notes.md)
  anchor_at: state  # state (the ego) | origin (the perturbed frame's origin: measured worse, docs/learning.md)
  anchor_heading: state  # state (along the ego's heading) | frame (along the frame's x-axis: docs/learning.md)
  output_scale: [2.0, 2.0, 0.2]
  state_input: false  # true: an embedding of the MPC's x0 is added to the context (not in the paper; docs/learning.md)

nms:  # modules.physics.TrajectorySampler
  enabled: true  # false: Table 2 "w/o NMS Sampling" (the K mode means)
  num_samples: 6
  threshold: 1.4  # d_NMS (m)
  samples_per_mode: 4  # M_sub: not in the paper
  mean_first: true  # each mode's first candidate is its mean (the executed plan is the top mode's mean); the paper: false

sector:  # modules.physics.SectorConstraint
  enabled: true  # false: Table 2 "w/o Sector Constraints"
  mode: origin  # origin (the appendix) | per_step (each point vs the previous one)
  r_max: 50.0  # m; the paper's 10 m cannot hold 3 s at urban speed; re-check on the data
  r_max_per_step: 4.0  # m per 0.2 s step (per_step mode)
  theta_max: 0.7853981633974483  # pi / 4

mpc:  # modules.mpc.MPCSmoother keywords, plus enabled and solver
  enabled: true  # false: Table 2 "w/o MPC Smoothing"
  solver: batched  # batched (differentiable, training) | slsqp (the paper's, CPU, no gradient)
  dt: 0.2  # the trajectory step; the table's 0.1 s conflicts with 15 steps at 5 Hz
  pos_w: 1.0  # not in the table (position tracking is the reference weight)
  yaw_w: 1.0
  acc_w: 0.1
  yaw_vel_w: 0.1
  yaw_acc_w: 0.1
  control_w: 0.01
  yaw_control_w: 0.001
  yaw_rate_reference: true  # psi_dot against the reference's yaw rate (0 in the paper's reading: recipe=paper)
  max_curvature: null  # 1/m: |psi_dot| <= this x |v_x| (0.2: a 5 m turning radius; no turning in place); null: the paper's free yaw rate
  jerk_w: 0.01
  u_min: [-6.0, -4.0, -1.0]  # a_x, a_y (m/s^2), psi_dot (rad/s): not in the paper
  u_max: [4.0, 4.0, 1.0]
  iterations: 5  # batched solver's Gauss-Newton iterations
  damping: 1.0e-6
  slsqp_maxiter: 200
  slsqp_ftol: 1.0e-10
  # The table's wheelbase (3.089 m) belongs to the appendix's bicycle model; the Methods' dynamics used here
  # have none, so it is not a setting.

loss:  # modules.losses.PhysVarMixLoss
  yaw_weight: 1.0  # not in the paper: the MPC's yaw_w
  unc_weight: 0.1
  kl_weight: 0.01
  aux_weight: 0.3  # mu: mixture NLL of the ground truth; 0 = Table 2 "w/o Auxiliary Losses"

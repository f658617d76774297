# BC-perturb (Table 1; docs/baselines.md): l5kit's vectorised behaviour cloning with the ego-pose perturbation,
# on PhysVarMix's scene encoder (python train.py experiment=baseline/bc_perturb). Each section is the constructor
# of the part of the same name in modules/baselines/bc_perturb.py; `inputs` is shared with the datamodule.
_target_: modules.baselines.bc_perturb.BCPerturbModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their step; this many in a row stop the run

inputs:  # modules.batch.InputSpec: what the datamodule feeds
  causal_len: 1  # one frame: no causal window
  causal_interval: 1
  future_steps: 15  # the platform's horizon, 3 s at 5 Hz (l5kit: 12 steps of 0.1 s)
  ego_dim: 7
  ego_mode: position  # in the ego's own frame a constant: no ego state (l5kit: history_num_frames_ego 0)
  frame: ego  # the sample frame is the (perturbed) ego pose, x-axis along its heading (l5kit's agent frame)
  perturb_std: 0.0  # no origin noise (PhysVarMix's Data.Std)
  ego_perturb:  # pipelines.perturbation.EgoPerturbation, training only
    prob: 0.5  # l5kit's BC-perturb: probability and the offsets' stds (body frame)
    lateral_std: 0.5
    longitudinal_std: 1.5
    yaw_std: 0.5235987755982988  # pi / 6
    lookahead_s: 1.0  # ours from here on: the kinematic refit's controller and limits
    min_lookahead_m: 4.0
    max_curvature: 0.2
    accel_min: -4.0
    accel_max: 3.0
    progress_gain: 2.0
    speed_gain: 2.8
    min_travel_m: 5.0
  num_agents: 30  # the platform's features, as PhysVarMix's (docs/baselines.md: l5kit's differ)
  agent_history: 12
  agent_feat_dim: 7
  num_lanes: 30
  lane_points: 20
  lane_feat_dim: 10
  num_crosswalks: 12
  crosswalk_points: 13
  cross_feat_dim: 5

transformer:  # modules.scene_encoder.TransformerSpec: PhysVarMix's
  d_model: 128
  num_heads: 8
  dim_feedforward: 128
  dropout: 0.1
  dropout_draws: bits16  # modules/dropout.py: four 16-bit draws a 64-bit word; bernoulli: torch's (runs before 2026-12-21)

encoder:  # modules.scene_encoder.SceneEncoder: PhysVarMix's (with the head: Table 1's 1.8M parameters)
  local_layers: 6
  global_layers: 6
  ego_dropout: 0.0

head:  # the ego token -> MLP (Linear, LayerNorm, ReLU, Linear) -> future_steps x (x, y, yaw)
  hidden_dim: 128
  xy_scale_per_step: [2.0, 0.2]  # m: step t's x, y are read out in units of t x this (l5kit's target normalisation)

loss:  # modules.losses.normalised_l1: l5kit's L1 in the head's units
  weights: [1.0, 1.0, 1.0]  # x, y, yaw (l5kit's weights_scaling)

optim:  # PlanningModule: AdamW and the per-step learning-rate factor, as PhysVarMix's
  lr: 5.0e-4
  weight_decay: 0.001
  schedule: cosine
  warmup_steps: 500
  min_lr_ratio: 0.05

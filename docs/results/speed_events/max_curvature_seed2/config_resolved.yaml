dataset:
  name: lyft
  root: data/sample/lyft
  splits:
  - train
  - validate
  label_threshold: 0.5
  map_path: data/sample/lyft/semantic_map/semantic_map.pb
  meta_path: data/sample/lyft/meta.json
  allow_missing_map: false
  train_split: train
  val_split: validate
  test_split: test
  log_splits:
    train: null
    val: null
    test: null
features:
  history_frames: 12
  agent_radius_m: 50.0
  lane_points: 20
  lane_radius_m: 35.0
  crosswalk_points: 13
  crosswalk_radius_m: 35.0
  future_steps: 15
  future_step_s: 0.2
  frame_rate_hz: 10.0
model:
  inputs:
    num_agents: 30
    agent_history: 12
    agent_feat_dim: 7
    num_lanes: 30
    lane_points: 20
    lane_feat_dim: 10
    num_crosswalks: 12
    crosswalk_points: 13
    cross_feat_dim: 5
    future_steps: 15
    causal_len: 15
    causal_interval: 2
    ego_dim: 7
    ego_mode: goal
    perturb_std: 2.0
  transformer:
    d_model: 128
    num_heads: 8
    dim_feedforward: 128
    dropout: 0.1
    dropout_draws: bits16
  optim:
    lr: 0.0005
    weight_decay: 0.001
    schedule: cosine
    warmup_steps: 500
    min_lr_ratio: 0.05
  _target_: modules.lightning_module.PhysVarMixModule
  max_nonfinite_in_a_row: 20
  encoder:
    local_layers: 6
    global_layers: 6
    ego_dropout: 0.0
  causal:
    enabled: true
    num_layers: 6
    train_aggregation: mean
    eval_aggregation: newest
  head:
    num_modes: 6
    act_dim: 3
    latent_dim: 16
    latent: true
    log_var_max: 10.0
    anchor: lane
    anchor_at: state
    anchor_heading: state
    output_scale:
    - 2.0
    - 2.0
    - 0.2
    state_input: false
  nms:
    enabled: true
    num_samples: 6
    threshold: 1.4
    samples_per_mode: 4
    mean_first: true
  sector:
    enabled: true
    mode: origin
    r_max: 50.0
    r_max_per_step: 4.0
    theta_max: 0.7853981633974483
  mpc:
    enabled: true
    solver: batched
    dt: 0.2
    pos_w: 1.0
    yaw_w: 1.0
    acc_w: 0.1
    yaw_vel_w: 0.1
    yaw_acc_w: 0.1
    control_w: 0.01
    yaw_control_w: 0.001
    yaw_rate_reference: true
    max_curvature: null
    jerk_w: 0.01
    u_min:
    - -6.0
    - -4.0
    - -1.0
    u_max:
    - 4.0
    - 4.0
    - 1.0
    iterations: 5
    damping: 1.0e-06
    slsqp_maxiter: 200
    slsqp_ftol: 1.0e-10
  loss:
    yaw_weight: 1.0
    unc_weight: 0.1
    kl_weight: 0.01
    aux_weight: 0.3
footprint:
  length: 4.87
  width: 1.85
  centre_offset: 0.0
simulation:
  history_s: 0.0
  horizon_s: null
  replan_every: 1
  reactive_agents: false
  reactive_model: logged_path
  ego_controller: perfect
  lqr:
    q_longitudinal: 10.0
    r_longitudinal: 1.0
    q_lateral_error: 1.0
    q_heading_error: 10.0
    q_steering_angle: 0.0
    r_lateral: 1.0
    discretization_s: 0.1
    tracking_horizon: 10
    jerk_penalty: 0.0001
    curvature_rate_penalty: 0.01
    stopping_gain: 0.5
    stopping_velocity: 0.2
  bicycle:
    wheelbase: 2.85
    rear_axle_offset: 1.425
    max_steering_angle: 1.0471975511965976
    accel_time_constant: 0.2
    steering_time_constant: 0.05
  idm:
    accel_max: 1.0
    decel_comfort: 2.0
    headway_s: 1.5
    min_gap_m: 1.0
    exponent: 4.0
    lookahead_m: 60.0
    corridor_m: 0.5
    min_travel_m: 1.0
  idm_agents:
    target_velocity: 10.0
    min_gap_to_lead_agent: 1.0
    headway_time: 1.5
    accel_max: 1.0
    decel_max: 2.0
    minimum_path_length: 20.0
    radius: 100.0
    max_route_len: 5
  footprint:
    length: 4.87
    width: 1.85
    centre_offset: 0.0
  nuplan_score: false
  offroad: lateral
  metrics:
    lateral_m: 2.0
    l5kit_m: 4.0
    drivable_m: 0.3
    discomfort_mps2: 3.0
    l5kit_horizon_frames: null
trainer:
  _target_: lightning.pytorch.Trainer
  accelerator: cpu
  devices: 1
  max_steps: 20
  max_epochs: -1
  val_check_interval: 10
  check_val_every_n_epoch: null
  limit_val_batches: 2
  log_every_n_steps: 5
  gradient_clip_val: 1.0
  deterministic: false
paths:
  data_dir: data
  shards_dir: data/shards
  output_dir: outputs
  run_dir: /tmp/curv/seed2
split: test
logs: null
task_name: evaluate
mode: closed_loop
ckpt: /tmp/t2wt/outputs/table1_benchmark/lyft/physvarmix/seed2/checkpoints/last.ckpt
policy: null
model_overrides:
  mpc:
    max_curvature: 0.2
num_scenes: 200
seeds:
- 0
batch_scenes: 64
open_loop:
  sample_stride: 10
  batch_size: 16
render:
  figures: 0
  animations: 0
wandb:
  enabled: false
  project: physvarmix
  entity: null
  mode: offline

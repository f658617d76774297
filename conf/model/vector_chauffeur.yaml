# Vector-Chauffeur (Table 1; docs/baselines.md): ChauffeurNet's training (the ego-pose perturbation with the
# kinematic refit, the ego's past poses with past motion dropout, imitation + environment losses) on PhysVarMix's
# vectorised scene encoder (python train.py experiment=baseline/vector_chauffeur). Each section is the
# constructor of the part of the same name in modules/baselines/vector_chauffeur.py (BC-perturb's, whose model it
# shares); `inputs` is shared with the datamodule.
defaults:  # the sections every model shares; this file states only where it differs from them
  - /inputs@inputs: default  # the feature counts and the horizon: conf/inputs/default.yaml (preprocessing's too)
  - transformer: scene_encoder  # PhysVarMix's: conf/model/transformer/
  - optim: default  # PhysVarMix's AdamW and schedule: conf/model/optim/default.yaml
  - _self_

_target_: modules.baselines.vector_chauffeur.VectorChauffeurModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their step; this many in a row stop the run

inputs:  # core.contract.InputSpec: what the datamodule feeds
  causal_len: 1  # one frame: the past is in the ego vector
  causal_interval: 1
  ego_mode: history  # the ego's past poses in the ego frame (ChauffeurNet's past agent poses)
  ego_history: 6  # poses: now and 0.2 s, ..., 1 s before (future_stride frames apart)
  ego_dim: 30  # 5 per pose (x, y, cos yaw, sin yaw, 1)
  frame: ego  # the sample frame is the (perturbed) ego pose, x-axis along its heading (ChauffeurNet's ego-centred view)
  perturb_std: 0.0  # no origin noise
  ego_perturb:  # core.perturbation.EgoPerturbation, training only
    prob: 0.5  # as BC-perturb's (l5kit's ChauffeurNet-style perturbation)
    lateral_std: 0.5
    longitudinal_std: 1.5
    yaw_std: 0.5235987755982988  # pi / 6
    lookahead_s: 1.0  # BC-perturb's refit controller and limits (core/perturbation.py)
    min_lookahead_m: 4.0
    max_curvature: 0.2
    accel_min: -4.0
    accel_max: 3.0
    progress_gain: 2.0
    speed_gain: 2.8
    min_travel_m: 5.0
    past_blend_s: 1.0  # the history's span bends smoothly towards the perturbed pose (ChauffeurNet refits the past)

encoder:  # modules.scene_encoder.SceneEncoder (depths ours: Table 1's 1.5M parameters)
  local_layers: 5
  global_layers: 5
  ego_dropout: 0.5  # past motion dropout: the whole ego vector (its past poses) zeroed for half the training examples

head:  # the ego token -> MLP (Linear, LayerNorm, ReLU, Linear) -> future_steps x (x, y, yaw); a second MLP -> speeds
  hidden_dim: 128
  xy_scale_per_step: [2.0, 0.2]  # m: step t's x, y are read out in units of t x this (BC-perturb's)
  speed_scale: 10.0  # m/s: the speed read-out's unit (2 m per 0.2 s step, the x unit of the first step)

loss:  # imitation: modules.losses.normalised_l1 (waypoints, heading); the others: vector_chauffeur.py
  weights: [1.0, 1.0, 1.0]  # x, y, yaw of the imitation L1 (in the head's units)
  step_s: 0.2  # the target's step (speeds are displacements over it)
  speed_weight: 1.0  # per speed_scale of the speed read-out's L1 to the target's per-step speeds
  geometry_weight: 1.0  # the waypoints' distance to the target's path, step t's in the head's x unit (t x 2 m)
  onroad_weight: 1.0  # how far outside the lanes beyond the target's own, in the same units

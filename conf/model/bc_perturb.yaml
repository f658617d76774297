# BC-perturb (Table 1; docs/baselines.md): l5kit's vectorised behaviour cloning with the ego-pose perturbation,
# on PhysVarMix's scene encoder (python train.py experiment=baseline/bc_perturb). Each section is the constructor
# of the part of the same name in modules/baselines/bc_perturb.py; `inputs` is shared with the datamodule.
defaults:  # the sections every model shares; this file states only where it differs from them
  - /inputs@inputs: default  # PhysVarMix's feature counts and 3 s horizon (l5kit's differ: docs/baselines.md)
  - transformer: scene_encoder  # PhysVarMix's: conf/model/transformer/
  - optim: default  # PhysVarMix's AdamW and schedule: conf/model/optim/default.yaml
  - _self_

_target_: modules.baselines.bc_perturb.BCPerturbModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their step; this many in a row stop the run

inputs:  # core.contract.InputSpec: what the datamodule feeds
  causal_len: 1  # one frame: no causal window
  causal_interval: 1
  ego_dim: 7
  ego_mode: position  # in the ego's own frame a constant: no ego state (l5kit: history_num_frames_ego 0)
  frame: ego  # the sample frame is the (perturbed) ego pose, x-axis along its heading (l5kit's agent frame)
  perturb_std: 0.0  # no origin noise (PhysVarMix's Data.Std)
  ego_perturb:  # core.perturbation.EgoPerturbation, training only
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

encoder:  # modules.scene_encoder.SceneEncoder: PhysVarMix's (with the head: Table 1's 1.8M parameters)
  local_layers: 6
  global_layers: 6
  ego_dropout: 0.0

head:  # the ego token -> MLP (Linear, LayerNorm, ReLU, Linear) -> future_steps x (x, y, yaw)
  hidden_dim: 128
  xy_scale_per_step: [2.0, 0.2]  # m: step t's x, y are read out in units of t x this (l5kit's target normalisation)

loss:  # modules.losses.normalised_l1: l5kit's L1 in the head's units
  weights: [1.0, 1.0, 1.0]  # x, y, yaw (l5kit's weights_scaling)

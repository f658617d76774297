# UrbanDriver (Table 1; docs/baselines.md): l5kit's VectorizedUnrollModel, BC-perturb's network trained closed loop
# through a differentiable simulator on PhysVarMix's scene encoder (python train.py experiment=baseline/urban_driver).
# Each section is the constructor of the part of the same name in modules/baselines/urban_driver.py (BC-perturb's,
# whose model it shares); `inputs` is shared with the datamodule.
defaults:  # the sections every model shares; this file states only where it differs from them
  - /inputs@inputs: default  # PhysVarMix's feature counts and 3 s horizon (l5kit's differ: docs/baselines.md)
  - transformer: scene_encoder  # PhysVarMix's: conf/model/transformer/
  - optim: default  # PhysVarMix's AdamW and schedule: conf/model/optim/default.yaml
  - _self_

_target_: modules.baselines.urban_driver.UrbanDriverModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their step; this many in a row stop the run

inputs:  # core.contract.InputSpec: what the datamodule feeds
  causal_len: 15  # the unroll's frames: the whole horizon, 15 plan steps = 3 s (l5kit unrolls its horizon, 1.2 s)
  causal_interval: 2  # one plan step (future_stride frames): frame u + 1 is where frame u's first step should lead
  frame_targets: true  # every window frame's own logged future: the unroll's targets and logged poses
  ego_dim: 7
  ego_mode: position  # in the ego's own frame a constant: nothing to re-express (l5kit: history_num_frames_ego 1)
  frame: ego  # every frame in its ego's pose, x-axis along its heading (l5kit's agent frame); the unroll moves it
  perturb_std: 0.0  # no origin noise, no ego perturbation: the unroll's own drift replaces them

encoder:  # modules.scene_encoder.SceneEncoder: PhysVarMix's (with the head: Table 1's 1.8M parameters)
  local_layers: 6
  global_layers: 6
  ego_dropout: 0.0

head:  # BC-perturb's: the ego token -> MLP (Linear, LayerNorm, ReLU, Linear) -> future_steps x (x, y, yaw)
  hidden_dim: 128
  xy_scale_per_step: [2.0, 0.2]  # m: step t's x, y are read out in units of t x this (l5kit's target normalisation)

loss:  # modules.losses.normalised_l1 over the unroll: l5kit's L1 in the head's units, frame u's steps weighted
  weights: [1.0, 1.0, 1.0]  # x, y, yaw (l5kit's weights_scaling)
  discount: 0.8  # frame u of the unroll weighs discount ** u (l5kit's discount_factor)
  detach_unroll: true  # no gradient through the driven poses (l5kit's example config; better on the samples:
  # docs/baselines.md); false: back-propagation through time

# Raster-perturb (Table 1's Lyft row; docs/baselines.md): l5kit's rasterised planner, a ResNet-50 on the BEV
# raster of the current frame, trained with BC-perturb's ego perturbation (python train.py
# experiment=baseline/raster_perturb). Each section is the constructor of the part of the same name in
# modules/baselines/raster_perturb.py; `inputs` is shared with the datamodule.
defaults:  # the sections every model shares; this file states only where it differs from them
  - /inputs@inputs: default  # the feature counts and the horizon: conf/inputs/default.yaml (preprocessing's too)
  - optim: default  # PhysVarMix's AdamW and schedule: conf/model/optim/default.yaml
  - _self_

_target_: modules.baselines.raster_perturb.RasterPerturbModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their step; this many in a row stop the run

inputs:  # core.contract.InputSpec: what the datamodule feeds
  causal_len: 1  # one frame: no causal window
  causal_interval: 1
  ego_dim: 7
  ego_mode: position  # the vector features are built too (validation figures) but not read by the model
  frame: ego  # the sample frame (and the raster) is the (perturbed) ego pose, x-axis along its heading
  perturb_std: 0.0  # no origin noise (PhysVarMix's Data.Std)
  raster:  # pipelines.raster.RasterConfig: l5kit's py_semantic raster
    size_px: 224
    pixel_m: 0.5
    ego_center: [0.25, 0.5]
    history_frames: 5  # agents' boxes at t and 5 older frames (l5kit's history_num_frames 5; docs/baselines.md)
    history_stride: 1  # 0.1 s apart
    ego_history: false  # the ego's box at t only (l5kit's render_ego_history: False)
    ego_length: ${footprint.length}  # the dataset's ego box (conf/footprint/)
    ego_width: ${footprint.width}
    ego_centre_offset: ${footprint.centre_offset}
  ego_perturb:  # core.perturbation.EgoPerturbation, training only: BC-perturb's (conf/model/bc_perturb.yaml)
    prob: 0.5
    lateral_std: 0.5
    longitudinal_std: 1.5
    yaw_std: 0.5235987755982988  # pi / 6
    lookahead_s: 1.0
    min_lookahead_m: 4.0
    max_curvature: 0.2
    accel_min: -4.0
    accel_max: 3.0
    progress_gain: 2.0
    speed_gain: 2.8
    min_travel_m: 5.0
  # the vector features (conf/inputs/default.yaml) are built beside the raster; the model does not read them

backbone:  # modules.resnet.ResNet: ResNet-50 (bottleneck blocks per stage; the stem's width, 64 ... 2048 out)
  blocks: [3, 4, 6, 3]
  width: 64

head:  # the ResNet's 2048 features -> Linear (l5kit's fc) -> future_steps x (x, y, yaw)
  xy_scale_per_step: [2.0, 0.2]  # m: step t's x, y are read out in units of t x this (BC-perturb's)

loss:  # modules.losses.normalised_l1: l5kit's L1 in the head's units
  weights: [1.0, 1.0, 1.0]  # x, y, yaw

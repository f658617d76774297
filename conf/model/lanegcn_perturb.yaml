# LaneGCN-perturb (Table 1, nuPlan; docs/baselines.md): LaneGCN's MapNet / ActorNet / FusionNet (Liang et al.,
# 2020) predicting the ego's trajectory, trained with BC-perturb's ego perturbation and L1 loss
# (python train.py experiment=baseline/lanegcn_perturb dataset=nuplan). Each section is the constructor of the
# part of the same name in modules/baselines/lanegcn.py; `inputs` is shared with the datamodule.
defaults:  # the sections every model shares; this file states only where it differs from them
  - /inputs@inputs: default  # the feature counts and the horizon: conf/inputs/default.yaml (preprocessing's too)
  - transformer: default  # the feature width (LaneGCN's n_actor = n_map = 128) and the fusion's attention
  - optim: default  # PhysVarMix's AdamW and schedule: conf/model/optim/default.yaml
  - _self_

_target_: modules.baselines.lanegcn.LaneGCNModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their step; this many in a row stop the run

inputs:  # core.contract.InputSpec: what the datamodule feeds
  causal_len: 1  # one frame
  causal_interval: 1
  ego_mode: history  # the ego is an actor: its past poses in the ego frame
  ego_history: 6  # poses: now and 0.2 s, ..., 1 s before (agents are read at the same steps)
  ego_dim: 30  # 5 per pose (x, y, cos yaw, sin yaw, 1)
  frame: ego  # the sample frame is the (perturbed) ego pose, x-axis along its heading
  perturb_std: 0.0  # no origin noise
  lane_graph: true  # the selected lanes' successor / predecessor / left / right matrices (pipelines/lane_graph.py)
  ego_perturb:  # core.perturbation.EgoPerturbation, training only
    prob: 0.5  # BC-perturb's (l5kit's)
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
    past_blend_s: 1.0  # the ego actor's history bends towards the perturbed pose (Vector-Chauffeur's)
  # the feature counts are PhysVarMix's (conf/inputs/default.yaml): lane_points 20 are 19 lane nodes (segments) per
  # lane; the crosswalks are fed but not read (LaneGCN's map is its lane graph)

encoder:  # LaneGCN's networks (modules/baselines/lanegcn.py)
  local_layers: 4  # MapNet's residual LaneConv blocks (LaneGCN's 4)
  global_layers: 1  # attention layers per fusion stage A2L, L2A, A2A (LaneGCN's 2; ours to match Table 1's 2.0M)
  fusion_lane_layers: 1  # L2L's LaneConv blocks (LaneGCN's 4; ours: the budget)
  dilations: [1, 2, 4, 8, 16, 32]  # the predecessor / successor adjacency powers (LaneGCN's)
  radius_m:  # a key takes part within this distance of its query (LaneGCN's actor2map, map2actor, actor2actor)
    actor_to_lane: 7.0
    lane_to_actor: 6.0
    actor_to_actor: 100.0

head:  # the ego's feature -> MLP (Linear, LayerNorm, ReLU, Linear) -> future_steps x (x, y, yaw)
  hidden_dim: 128
  xy_scale_per_step: [2.0, 0.2]  # m: BC-perturb's per-step units (l5kit's target normalisation)

loss:  # modules.losses.normalised_l1: BC-perturb's L1 in the head's units
  weights: [1.0, 1.0, 1.0]  # x, y, yaw

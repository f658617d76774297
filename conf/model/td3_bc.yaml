# TD3+BC (Table 1; docs/baselines.md): offline RL (Fujimoto and Gu 2021) on the shards' transitions, on
# PhysVarMix's scene encoder (python train.py experiment=baseline/td3_bc). Each section is the constructor of the
# part of the same name in modules/baselines/td3_bc.py (the reward: td3_reward.py); `inputs` is shared with the
# datamodule.
defaults:  # the sections every model shares; this file states only where it differs from them
  - /inputs@inputs: default  # the feature counts and the horizon (the action is the 15-step plan): conf/inputs/
  - transformer: scene_encoder  # PhysVarMix's: conf/model/transformer/
  - optim: default  # conf/model/optim/default.yaml, every value replaced below (TD3's)
  - _self_

_target_: modules.baselines.td3_bc.TD3BCModule
max_nonfinite_in_a_row: 20  # non-finite losses skip their update; this many in a row stop the run
actor_ego_velocity: false  # zeroed in the actor's view, as BC-perturb's ego input has none (true: it sees it; the
  # critics always do). Seeing it gave the better open loop and the worse closed loop (docs/baselines.md, TD3+BC)

inputs:  # core.contract.InputSpec: what the datamodule feeds
  causal_len: 2  # a transition: frame 0 is s, frame 1 is s' (with per-frame targets: the experiment's datamodule)
  causal_interval: 2  # the stored frames per 0.2 s plan step (features' future stride at 10 Hz): s' is one step on
  ego_dim: 7
  ego_mode: full  # an RL state carries the ego's velocity: x, y, cos yaw, sin yaw, vx, vy, 1 in its own frame
  frame: ego  # the sample frame is the ego pose, x-axis along its heading (BC-perturb's)
  perturb_std: 0.0  # no origin noise, no ego perturbation: the transitions are the log's

encoder:  # modules.scene_encoder.SceneEncoder, one for the actor and one for the critics (Table 1's 2.8M)
  local_layers: 4
  global_layers: 4
  ego_dropout: 0.0

head:  # the actor: BC-perturb's ego token -> MLP (Linear, LayerNorm, ReLU, Linear) -> future_steps x (x, y, yaw)
  hidden_dim: 128
  xy_scale_per_step: [2.0, 0.2]  # m: the action's units, step t's x, y in t x this (BC-perturb's)

critic:  # twin Q MLPs on [the critic encoder's ego token, the action]: TD3's 256-256
  hidden_dim: 256

td3:  # modules.baselines.td3_bc.TD3Config: TD3's and TD3+BC's values, but for alpha and bc_loss
  discount: 0.99
  tau: 0.005
  policy_noise: 0.2  # in the action's normalised units
  noise_clip: 0.5
  policy_freq: 2
  alpha: 0.0556  # TD3+BC's 2.5 over the plan's 45 numbers; 2.5 made the plans run ahead (docs/baselines.md)
  bc_loss: l1  # the actor's BC term: BC-perturb's loss in the same units (mse: TD3+BC's squared error)

reward:  # modules.baselines.td3_reward.RewardConfig: ours (docs/baselines.md), over the action's first 0.2 s step
  collision_penalty: 10.0  # the ego footprint overlaps a logged agent's box (terminal)
  offroute_penalty: 2.0  # the first-step position is more than offroute_m from the logged path
  offroute_m: 2.0  # the platform's lateral off-road distance (docs/evaluation.md)
  agent_sizes: [[4.5, 1.9], [0.6, 0.6], [1.8, 0.7]]  # length, width (m): vehicle, pedestrian, cyclist (no extents in the batch)
footprint: ${footprint}  # the dataset's ego box (conf/footprint)

transitions:  # modules.baselines.td3_reward.TransitionConfig: training rows from states off the log (docs/baselines.md)
  perturbed_fraction: 0.5  # share of the eligible rows replaced by a perturbed start with its refit action (0: the log's only)
  noisy_fraction: 0.5  # share of those whose action is the refit moved sideways (leaves the path; critic only)
  noise_lateral_std_m: 2.0  # the sideways move, N(0, this^2) m
  step_s: 0.2  # the plan step (the refit's dt, s''s velocity)
  perturb:  # core.perturbation.EgoPerturbation: BC-perturb's offsets and refit (conf/model/bc_perturb.yaml)
    lateral_std: 0.5
    longitudinal_std: 1.5
    yaw_std: 0.5235987755982988  # pi / 6

normalise:  # StateNormaliser: mean / std per feature channel estimated at fit start
  batches: 20  # training batches of the estimate

optim:  # both Adams (critics, actor) and PlanningModule's per-step learning-rate factor: TD3's 3e-4, decayed as
  # BC-perturb's (TD3's constant rate, schedule: constant and weight_decay: 0, drove off the road: docs/baselines.md)
  lr: 3.0e-4
  weight_decay: 0.001
  schedule: cosine
  warmup_steps: 0
  min_lr_ratio: 0.05

methods:
  bc:
    label: BC
    module:
      _target_: modules.ring_road.bc.BCPolicy
      history_steps: 10
      hidden_dim: 128
      num_layers: 2
      lr: 0.001
      weight_decay: 0.0
  bc_perturb:
    label: BC-perturb
    data:
      perturb:
        prob: 0.5
        lateral_std: 0.5
        yaw_std: 0.5235987755982988
        lookahead: 10.0
    module:
      _target_: modules.ring_road.bc.BCPolicy
      history_steps: 10
      hidden_dim: 128
      num_layers: 2
      lr: 0.001
      weight_decay: 0.0
  urban_driver:
    label: UrbanDriver
    data:
      future_steps: 10
    module:
      _target_: modules.ring_road.urban_driver.UrbanDriverRingPolicy
      history_steps: 10
      hidden_dim: 128
      num_layers: 2
      lr: 0.001
      weight_decay: 0.0
      discount: 0.8
  ccil:
    label: CCIL
    module:
      _target_: modules.ring_road.ccil.CCILRingPolicy
      history_steps: 10
      hidden_dim: 128
      num_layers: 2
      origin_std: 1.0
      lr: 0.001
      weight_decay: 0.0
  physvarmix:
    label: PhysVarMix
    data:
      future_steps: 1
      perturb:
        prob: 0.5
        lateral_std: 0.5
        yaw_std: 0.5235987755982988
        lookahead: 10.0
    module:
      _target_: modules.ring_road.physvarmix_policy.PhysVarMixRingPolicy
      history_steps: 10
      future_steps: 1
      d_model: 128
      num_layers: 2
      head:
        num_modes: 6
        act_dim: 3
        latent_dim: 16
        latent: true
        log_var_max: 10.0
      nms:
        enabled: true
        num_samples: 6
        threshold: 1.4
        samples_per_mode: 4
        mean_first: true
      sector:
        enabled: true
        mode: origin
        r_max: 10.0
        r_max_per_step: 4.0
        theta_max: 0.7853981633974483
      mpc:
        enabled: true
        dt: 0.1
        pos_w: 1.0
        yaw_w: 1.0
        acc_w: 0.1
        yaw_vel_w: 0.1
        yaw_acc_w: 0.1
        control_w: 0.01
        yaw_control_w: 0.001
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
        yaw_rate_reference: true
      loss:
        yaw_weight: 1.0
        unc_weight: 0.1
        kl_weight: 0.01
        aux_weight: 0.3
      lr: 0.001
      weight_decay: 0.001
seed: 0
threads: 1
data:
  _target_: datamodules.ring_road.RingRoadDataModule
  batch_size: 256
  history_steps: 10
  future_steps: 1
  radius_min: 10.0
  radius_max: 100.0
  seed: 0
  perturb: null
perturbation:
  prob: 0.5
  lateral_std: 0.5
  yaw_std: 0.5235987755982988
  lookahead: 10.0
trainer:
  _target_: lightning.Trainer
  max_steps: 1000
  accelerator: cpu
  devices: 1
  log_every_n_steps: 50
  enable_checkpointing: false
  enable_progress_bar: false
  enable_model_summary: false
evaluation:
  radius: 50.0
  steps: 100
  repetitions: 100
  seed: 1
  threshold: 2.0

# @package _global_
# PhysVarMix: the 32 agent-frame inputs through the policy MLP, then modules/'s mixture head, NMS sampling,
# sector constraint and MPC, trained with PhysVarMixLoss (modules/ring_road/physvarmix_policy.py) on the
# perturbed histories BC-perturb uses.
# Sections mirror conf/model/physvarmix.yaml; values are the paper's table unless a comment says otherwise.
methods:
  physvarmix:
    label: PhysVarMix
    data:
      future_steps: 1  # the head's horizon: the next pose, as in the appendix (MPC: 10 steps of 0.1 s)
      # The paper's perturbation augmentation (Table 2's chosen Data.Std row trains PhysVarMix on perturbed
      # ego states): on the ring the histories drift off the circle and the targets lead back, as BC-perturb's.
      # The plain-BC-data row of docs/ring-road.md: methods.physvarmix.data.perturb=null.
      perturb: ${perturbation}
    module:
      _target_: modules.ring_road.physvarmix_policy.PhysVarMixRingPolicy
      history_steps: ${data.history_steps}
      future_steps: ${methods.physvarmix.data.future_steps}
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
        mean_first: true  # the executed trajectory is the top mode's mean (conf/model/physvarmix.yaml)
      sector:
        enabled: true
        mode: origin
        r_max: 10.0  # the table's 10 m (1 m per step here)
        r_max_per_step: 4.0
        theta_max: 0.7853981633974483  # pi / 4
      mpc:
        enabled: true  # false: the executed step is the top reference itself (docs/ring-road.md, "w/o MPC")
        dt: 0.1  # the table's MPC time step: 10 MPC steps per 1 Hz ring-road step (references interpolated); 0.2
                 # until 2026-12-22, 0.29 m worse over 10 seeds (docs/ring-road.md)
        pos_w: 1.0
        yaw_w: 1.0
        acc_w: 0.1
        yaw_vel_w: 0.1
        yaw_acc_w: 0.1
        control_w: 0.01
        yaw_control_w: 0.001
        jerk_w: 0.01
        u_min: [-6.0, -4.0, -1.0]
        u_max: [4.0, 4.0, 1.0]
        iterations: 5
        yaw_rate_reference: true  # psi_dot against the reference's: no steady-state under-turning on the ring
      loss:
        yaw_weight: 1.0
        unc_weight: 0.1
        kl_weight: 0.01
        aux_weight: 0.3
      lr: 1.0e-3
      weight_decay: 0.001

# @package _global_
# BC-perturb: BC's module on histories drifted off the circle, targets refit by pure pursuit back to it
# (the `perturbation` of conf/ring_road/main.yaml).
methods:
  bc_perturb:
    label: BC-perturb
    data:
      perturb: ${perturbation}
    module:
      _target_: modules.ring_road.bc.BCPolicy
      history_steps: ${data.history_steps}
      hidden_dim: 128
      num_layers: 2
      lr: 1.0e-3
      weight_decay: 0.0

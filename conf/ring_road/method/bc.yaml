# @package _global_
# Plain behaviour cloning on the expert stream (modules/ring_road/bc.py).
methods:
  bc:
    label: BC
    module:
      _target_: modules.ring_road.bc.BCPolicy
      history_steps: ${data.history_steps}
      hidden_dim: 128  # not in the paper; the same policy MLP for every method
      num_layers: 2
      lr: 1.0e-3
      weight_decay: 0.0

# @package _global_
# CCIL: nearest circle points in per-pose frames with a noisy origin, x-axis at the circle centre
# (modules/ring_road/ccil.py).
methods:
  ccil:
    label: CCIL
    module:
      _target_: modules.ring_road.ccil.CCILRingPolicy
      history_steps: ${data.history_steps}
      hidden_dim: 128
      num_layers: 2
      origin_std: 1.0  # m, training only
      lr: 1.0e-3
      weight_decay: 0.0

# @package _global_
# UrbanDriver: BC's policy trained closed loop through the differentiable ring simulator
# (modules/ring_road/urban_driver.py); the unroll is as long as the data's future.
methods:
  urban_driver:
    label: UrbanDriver
    data:
      future_steps: 10  # unroll horizon (steps); not in the paper
    module:
      _target_: modules.ring_road.urban_driver.UrbanDriverRingPolicy
      history_steps: ${data.history_steps}
      hidden_dim: 128
      num_layers: 2
      lr: 1.0e-3
      weight_decay: 0.0
      discount: 0.8

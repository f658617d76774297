# @package _global_
# BC-perturb: BC's module on histories drifted off the circle, targets refit by pure pursuit back to it
# (datamodules/ring_road.py Perturbation; offsets from baselines-and-conventions.md). A longitudinal offset is a
# no-op on the ring (rotational symmetry), so only the lateral and yaw ones are drawn.
methods:
  bc_perturb:
    label: BC-perturb
    data:
      perturb:
        prob: 0.5
        lateral_std: 0.5  # m
        yaw_std: 0.5235987755982988  # pi / 6
        lookahead: 10.0  # m of arc, pure pursuit's look-ahead; not in the paper (5 m made the clone oscillate)
    module:
      _target_: modules.ring_road.bc.BCPolicy
      history_steps: ${data.history_steps}
      hidden_dim: 128
      num_layers: 2
      lr: 1.0e-3
      weight_decay: 0.0

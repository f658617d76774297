# @package _global_
# The ring-road experiment (paper appendix "A Simple Simulated Scenario"; issue 7): python -m pipelines.ring_road.
# Each method is one file of conf/ring_road/method/ adding methods.<name> (module + data overrides); run a
# subset with e.g. 'ring_road/method=[bc,ccil]'.
defaults:
  - /ring_road/method: [bc, bc_perturb, urban_driver, ccil, physvarmix]
  - _self_

seed: 0  # training: Lightning's seed_everything per method and the expert stream
threads: 1  # torch threads (the MLPs gain nothing from a second core)

data:  # datamodules.ring_road.RingRoadDataModule; a method's `data:` is merged over this
  _target_: datamodules.ring_road.RingRoadDataModule
  batch_size: 256  # not in the paper
  history_steps: 10  # the appendix's history_frames
  future_steps: 1  # target = the next pose
  radius_min: 10.0
  radius_max: 100.0
  seed: ${seed}
  perturb: null

# Drifted histories with targets refit back to the circle (datamodules/ring_road.py Perturbation; offsets from
# baselines-and-conventions.md): the perturbation of the methods that train on perturbed states (bc_perturb,
# physvarmix). A longitudinal offset is a no-op on the ring (rotational symmetry), so only the lateral and yaw
# ones are drawn.
perturbation:
  prob: 0.5
  lateral_std: 0.5  # m
  yaw_std: 0.5235987755982988  # pi / 6
  lookahead: 10.0  # m of arc, pure pursuit's look-ahead; not in the paper (5 m made the clone oscillate)

trainer:
  _target_: lightning.Trainer
  max_steps: 1000  # "training is conducted for 1000 iterations"
  accelerator: cpu
  devices: 1
  log_every_n_steps: 50
  enable_checkpointing: false
  enable_progress_bar: false
  enable_model_summary: false

evaluation:
  radius: 50.0  # the evaluation circle (m)
  steps: 100
  repetitions: 100
  seed: 1  # starting angles and any sampling at inference
  threshold: 2.0  # m: the "% of steps off by more than" column

hydra:
  run:
    dir: outputs/ring_road/${now:%Y-%m-%d_%H-%M-%S}
  job:
    name: ring_road  # run as python -m <package> (__main__): the log file and --help keep this name
    chdir: false

# python -m pipelines.preprocess [dataset=lyft|nuplan] [dataset.root=DIR] [num_workers=N] ...
# With no dataset given it converts both sample datasets (a two-job Hydra multirun).
defaults:
  - dataset: lyft
  - features: default
  - inputs: default         # the feature counts the shards are cut for, the models' (conf/inputs/default.yaml): no model
  - _self_

# No model here: features/default.yaml's ${model.inputs.*} read the same counts from the shared file instead.
features:
  history_frames: ${inputs.agent_history}
  lane_points: ${inputs.lane_points}
  crosswalk_points: ${inputs.crosswalk_points}
  future_steps: ${inputs.future_steps}

out_dir: data/shards
num_workers: 1
shard_index: 0            # this process converts the inputs i with i % num_shards == shard_index
num_shards: 1
# skip: a bad scene, block, log or file is skipped, recorded in the manifest, the rest converted; raise: stop
# at the first. Either way a split lost whole (no frames: nothing of it planned or read) exits 1
# (docs/failure-modes.md).
on_error: skip
# A rerun skips a unit whose parts are those it wrote: their sizes are always checked against the manifest's
# digests; verify=true re-hashes them too (sha256, reads every part). A part that differs is converted again.
verify: false
progress: true

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      dataset: lyft,nuplan
  sweep:
    dir: outputs/preprocess/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${dataset.name}_${shard_index}
  job:
    name: preprocess  # run as python -m <package> (__main__): the log file and --help keep this name
    chdir: false

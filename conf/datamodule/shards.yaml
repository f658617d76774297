# datamodules.shard_datamodule.ShardDataModule: streams data/shards/<dataset>/<split>.
_target_: datamodules.shard_datamodule.ShardDataModule
shards_dir: ${paths.shards_dir}/${dataset.name}
train_split: ${dataset.train_split}
val_split: ${dataset.val_split}
train_logs: ${dataset.log_splits.train}   # null: every scene of the split (nuPlan: the devkit-style log lists)
val_logs: ${dataset.log_splits.val}
features: ${features}
inputs: ${model.inputs}   # causal window, ego mode and perturbation std come from the model's input spec
train_aggregation: ${oc.select:model.causal.train_aggregation,mean}   # per_position: samples carry every frame's own targets (a model without a causal network: mean)
global_batch_size: 8      # over all devices; the per-device batch is this / world size
num_workers: 0
seed: ${seed}
sample_stride: 2          # every 2nd frame ends a training window
val_sample_stride: 25
pin_memory: false
fixed_windows: null       # N: train and validate on the split's first N windows only (experiment=overfit)

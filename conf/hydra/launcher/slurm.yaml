# The submitit SLURM launcher with this project's resources: `hydra/launcher=slurm shard_index=0,1,2,3 num_shards=4`
# (plain `hydra/launcher=submitit_slurm` uses the plugin's defaults).
defaults:
  - submitit_slurm
  - _self_

timeout_min: 240
cpus_per_task: 16
mem_gb: 64
nodes: 1
tasks_per_node: 1
array_parallelism: 64
partition: null

data_dir: data
shards_dir: ${.data_dir}/shards
output_dir: outputs
run_dir: ${hydra:runtime.output_dir}   # this run's folder (checkpoints, logs, resolved config)

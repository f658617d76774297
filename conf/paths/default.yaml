data_dir: data
shards_dir: ${.data_dir}/shards
output_dir: outputs

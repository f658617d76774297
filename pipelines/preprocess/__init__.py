"""Release -> Parquet shards: the dataset-agnostic driver, its units, the shard tables and their read-back."""

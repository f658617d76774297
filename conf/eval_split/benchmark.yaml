# @package _global_
# The benchmark split (make benchmark-data: Lyft scenes/test.zarr, 500 scenes; nuPlan splits/test/, 60 logs of 5
# scenes), from a city simulated with another traffic seed than training's: rates with intervals a few points wide.
split: ${dataset.test_split}
logs: ${dataset.log_splits.test}

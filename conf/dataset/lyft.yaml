# Lyft Level 5 in its release layout: <root>/scenes/<split>.zarr, semantic_map/semantic_map.pb, meta.json.
name: lyft
root: data/sample/lyft
splits: [train, validate]
label_threshold: 0.5      # l5kit's agent filter: keep agents whose real-class probability mass exceeds this
map_path: ${.root}/semantic_map/semantic_map.pb
meta_path: ${.root}/meta.json
allow_missing_map: false  # true: convert with empty map polylines (and a warning) when the map is absent
train_split: train        # the splits training reads from the shards
val_split: validate
test_split: test          # the benchmark split (make benchmark-data): scenes/test.zarr
log_splits:               # Lyft's splits are its release's zarr files: no log lists (every scene of a split)
  train: null
  val: null
  test: null

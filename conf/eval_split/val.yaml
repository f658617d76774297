# @package _global_
# The dataset's validation split (10 scenes on the sample): quick runs, make demo.
split: ${dataset.val_split}
logs: ${dataset.log_splits.val}   # only the scenes of these logs (nuPlan's held-out logs); null: every scene

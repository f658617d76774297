# nuPlan in its release layout: <root>/nuplan-v1.1/splits/<split>/*.db, maps under maps_root.
name: nuplan
root: ${oc.env:NUPLAN_DATA_ROOT,data/sample/nuplan}
splits: [mini]
maps_root: ${oc.env:NUPLAN_MAPS_ROOT,${.root}/maps}
allow_missing_map: false
train_split: mini         # the shard split training reads (the release folder)
val_split: mini
test_split: test          # the benchmark split (make benchmark-data): splits/test/
# Which logs each role reads, as the devkit's LogSplitter (splitter/nuplan.yaml: log_splits): training reads
# `train`, validation and evaluate.py read `val` (logs: in conf/evaluate.yaml). The sample's default holds out
# one log of each map that has two (Las Vegas, Boston); Pittsburgh and Singapore have one log each, trained on.
# null instead of a list reads every log of the split. A real release: paste the devkit's lists here.
log_splits:
  train: [2021.07.01.08.27.54_veh-35_00000_00100, 2021.07.01.09.49.52_veh-28_00000_00100,
          2021.07.01.10.23.22_veh-26_00000_00100, 2021.07.01.11.05.22_veh-12_00000_00100]
  val: [2021.07.01.12.23.57_veh-37_00000_00100, 2021.07.01.13.04.07_veh-47_00000_00100]
  test: null   # the benchmark's splits/test/ folder holds test logs only: all of them

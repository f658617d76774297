# nuPlan in its release layout: <root>/nuplan-v1.1/splits/<split>/*.db, maps under maps_root.
name: nuplan
root: ${oc.env:NUPLAN_DATA_ROOT,data/sample/nuplan}
splits: [mini]
maps_root: ${oc.env:NUPLAN_MAPS_ROOT,${.root}/maps}
allow_missing_map: false
train_split: mini         # the sample has only the mini split: training and validation share it
val_split: mini

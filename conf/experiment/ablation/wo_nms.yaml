# @package _global_
# Table 2 row "w/o NMS Sampling" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: wo_nms
ablation_label: "w/o NMS Sampling"
model:
  nms:
    enabled: false

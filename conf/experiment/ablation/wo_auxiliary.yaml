# @package _global_
# Table 2 row "w/o Auxiliary Losses" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: wo_auxiliary
ablation_label: "w/o Auxiliary Losses"
model:
  loss:
    aux_weight: 0.0

# @package _global_
# Table 2 row "w/o Regularization" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: wo_regularization
ablation_label: "w/o Regularization"
model:
  optim:
    weight_decay: 0.0

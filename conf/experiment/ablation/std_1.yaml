# @package _global_
# Table 2 row "Augmentation std=1" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: std_1
ablation_label: "Augmentation std=1"
model:
  inputs:
    perturb_std: 1.0

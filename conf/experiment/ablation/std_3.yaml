# @package _global_
# Table 2 row "Augmentation std=3" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: std_3
ablation_label: "Augmentation std=3"
model:
  inputs:
    perturb_std: 3.0

# @package _global_
# Table 2 row "Augmentation std=2 (Ours)" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: std_2
ablation_label: "Augmentation std=2 (Ours)"
model:
  inputs:
    perturb_std: 2.0

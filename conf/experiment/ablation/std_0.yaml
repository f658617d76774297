# @package _global_
# Table 2 row "No augmentation (std=0)" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: std_0
ablation_label: "No augmentation (std=0)"
model:
  inputs:
    perturb_std: 0.0

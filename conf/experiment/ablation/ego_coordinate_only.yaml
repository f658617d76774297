# @package _global_
# Table 2 row "Ego coordinate only" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: ego_coordinate_only
ablation_label: "Ego coordinate only"
model:
  inputs:
    ego_mode: position
    perturb_std: 0.0

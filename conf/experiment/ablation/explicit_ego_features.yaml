# @package _global_
# Table 2 row "Explicit ego features" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: explicit_ego_features
ablation_label: "Explicit ego features"
model:
  inputs:
    ego_mode: full
    perturb_std: 0.0

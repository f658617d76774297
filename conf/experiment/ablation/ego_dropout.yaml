# @package _global_
# Table 2 row "Ego dropout" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: ego_dropout
ablation_label: "Ego dropout"
model:
  inputs:
    ego_mode: full
    perturb_std: 0.0
  encoder:
    ego_dropout: 0.5

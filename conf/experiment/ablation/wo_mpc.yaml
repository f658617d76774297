# @package _global_
# Table 2 row "w/o MPC Smoothing" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: wo_mpc
ablation_label: "w/o MPC Smoothing"
model:
  mpc:
    enabled: false

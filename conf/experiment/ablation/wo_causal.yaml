# @package _global_
# Table 2 row "w/o Causal" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: wo_causal
ablation_label: "w/o Causal"
model:
  causal:
    enabled: false

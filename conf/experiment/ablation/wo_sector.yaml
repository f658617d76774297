# @package _global_
# Table 2 row "w/o Sector Constraints" (docs/paper-notes.md, Table 2 switches); Lyft, as in the paper.
defaults:
  - override /dataset: lyft
task_name: ablation
ablation_row: wo_sector
ablation_label: "w/o Sector Constraints"
model:
  sector:
    enabled: false

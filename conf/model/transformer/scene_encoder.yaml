# The models on PhysVarMix's vector scene encoder (modules/scene_encoder.py): default.yaml plus how its dropout draws
# (LaneGCN-perturb's own networks name none: conf/model/lanegcn_perturb.yaml takes default.yaml).
defaults:
  - default
  - _self_

dropout_draws: bits16  # modules/dropout.py: four 16-bit draws a 64-bit word; bernoulli: torch's (runs before 2026-12-21)

# PlanningModule's optimiser (modules/planning_module.py): torch.optim.AdamW and a per-step learning-rate factor
# (lr_factor), PhysVarMix's. The model configs extend it through their defaults lists (optim: default) and override
# only a key they change.
lr: 5.0e-4  # not in the paper (docs/learning.md)
weight_decay: 0.001  # regularisation weight lambda; 0 = Table 2 "w/o Regularization"
schedule: cosine  # constant | cosine (to min_lr_ratio x lr at the last step); not in the paper
warmup_steps: 500  # linear warm-up; not in the paper
min_lr_ratio: 0.05

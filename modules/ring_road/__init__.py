"""The ring-road toy of the paper's appendix: geometry (`ring`), the two input representations (`features`),
the closed-loop simulator (`simulator`), the shared policy MLP and LightningModule base (`policy`), one module
per method (`bc` for BC and BC-perturb, `urban_driver`, `ccil`, `physvarmix_policy`), the closed-loop scoring
(`evaluation`) and the run's outputs (`report`). Entry point: `python -m pipelines.ring_road`."""

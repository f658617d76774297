"""The ring-road toy's model parts (paper appendix): geometry of the circle and the expert (`ring`), the two
input representations (`features`), the differentiable self-driving `unroll`, the shared policy MLP and
LightningModule base (`policy`), one module per method (`bc` for BC and BC-perturb, `urban_driver`, `ccil`,
`physvarmix_policy`) and their loss (`loss`). Evaluation, report and entry point: `pipelines/ring_road/`."""

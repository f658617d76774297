"""The Table 1 baselines trained on the platform (docs/baselines.md): one module per baseline, each a
``modules.planning_module.PlanningModule`` on the shared scene encoder."""

"""Shared by the training and evaluation tests: a tiny model and the composed train and evaluate configs."""

from __future__ import annotations

from pathlib import Path

from pipelines.config import compose_config

# Small widths and one layer per transformer; the input shapes stay those of the shards.
TINY_MODEL = ["model.transformer.d_model=32", "model.transformer.num_heads=4", "model.transformer.dim_feedforward=32",
              "model.encoder.local_layers=1", "model.encoder.global_layers=1", "model.causal.num_layers=1",
              "model.inputs.causal_len=3", "model.mpc.iterations=2"]


def train_config(shards: Path, run_dir: Path, *overrides: str):
    return compose_config("train", [
        f"paths.shards_dir={shards}", f"paths.run_dir={run_dir}", "datamodule.global_batch_size=2",
        "datamodule.sample_stride=40", "trainer.limit_val_batches=1",
        # the small sample's one nuPlan log is in no log split: train and validate on every scene
        "dataset.log_splits.train=null", "dataset.log_splits.val=null",
        *TINY_MODEL, *overrides])


def eval_config(shards: Path, run_dir: Path, dataset: str, *overrides: str):
    """The evaluate config on the small sample's shards, without wandb or figures unless overridden."""
    if dataset == "nuplan":  # the small sample's one log is in no log split: every scene
        overrides = (f"dataset.maps_root={shards.parent / 'sample' / 'nuplan' / 'maps'}", "logs=null", *overrides)
    return compose_config("evaluate", [
        f"dataset={dataset}", f"paths.shards_dir={shards}", f"paths.run_dir={run_dir}", "wandb.enabled=false",
        "render.figures=0", "render.animations=0", *overrides])

"""Shared by the training and evaluation tests: a tiny model and the composed train config."""

from __future__ import annotations

from pathlib import Path

from hydra import compose, initialize_config_dir

CONF = Path(__file__).resolve().parents[1] / "conf"
# Small widths and one layer per transformer; the input shapes stay those of the shards.
TINY_MODEL = ["model.transformer.d_model=32", "model.transformer.num_heads=4", "model.transformer.dim_feedforward=32",
              "model.encoder.local_layers=1", "model.encoder.global_layers=1", "model.causal.num_layers=1",
              "model.inputs.causal_len=3", "model.mpc.iterations=2"]


def train_config(shards: Path, run_dir: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="train", overrides=[
            f"paths.shards_dir={shards}", f"paths.run_dir={run_dir}", "datamodule.global_batch_size=2",
            "datamodule.sample_stride=40", "trainer.limit_val_batches=1",
            # the small sample's one nuPlan log is in no log split: train and validate on every scene
            "dataset.log_splits.train=null", "dataset.log_splits.val=null",
            *TINY_MODEL, *overrides])

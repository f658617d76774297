"""Shared by the training and evaluation tests: a tiny model, the composed train and evaluate configs, and the
command-line overrides and read-back of a multi-process train.py run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from core.config import compose_config

# Small widths and one layer per transformer; the input shapes stay those of the shards.
TINY_MODEL = ["model.transformer.d_model=32", "model.transformer.num_heads=4", "model.transformer.dim_feedforward=32",
              "model.encoder.local_layers=1", "model.encoder.global_layers=1", "model.causal.num_layers=1",
              "model.inputs.causal_len=3", "model.mpc.iterations=2"]


ROOT = Path(__file__).resolve().parents[1]

# The baselines' tiny models (the same widths as TINY_MODEL's encoder).
_TINY_ENCODER = ["model.transformer.d_model=32", "model.transformer.num_heads=4",
                 "model.transformer.dim_feedforward=32", "model.encoder.local_layers=1",
                 "model.encoder.global_layers=1", "model.head.hidden_dim=32"]
TINY_BASELINES = {
    "bc_perturb": ["experiment=baseline/bc_perturb", *_TINY_ENCODER],
    "ccil": ["experiment=baseline/ccil", *_TINY_ENCODER, "model.causal.num_layers=1", "model.inputs.causal_len=3"],
    "vector_chauffeur": ["experiment=baseline/vector_chauffeur", *_TINY_ENCODER],
    "lanegcn_perturb": ["experiment=baseline/lanegcn_perturb", *_TINY_ENCODER],
    "raster_perturb": ["experiment=baseline/raster_perturb", "model.inputs.raster.size_px=32",
                       "model.inputs.raster.pixel_m=2.0", "model.inputs.raster.history_frames=1",
                       "model.backbone.blocks=[1,1,1,1]", "model.backbone.width=4"],
    "td3_bc": ["experiment=baseline/td3_bc", *_TINY_ENCODER, "model.critic.hidden_dim=32", "model.normalise.batches=2"],
    "urban_driver": ["experiment=baseline/urban_driver", *_TINY_ENCODER, "model.inputs.causal_len=3"],
}

# The small sample: 2 windows a batch, 6 batches an epoch, one validation batch.
SMALL_DATA = ["datamodule.global_batch_size=2", "datamodule.sample_stride=40", "++trainer.limit_val_batches=1",
              # the small sample's one nuPlan log is in no log split: train and validate on every scene
              "dataset.log_splits.train=null", "dataset.log_splits.val=null"]
# The tiny model on the small sample.
SMALL_RUN = [*SMALL_DATA, *TINY_MODEL]


def train_config(shards: Path, run_dir: Path, *overrides: str, model: list[str] = TINY_MODEL):
    """The train config on the small sample; ``model``: the tiny model's overrides (a baseline's:
    TINY_BASELINES[name])."""
    return compose_config("train", [f"paths.shards_dir={shards}", f"paths.run_dir={run_dir}", *SMALL_DATA, *model,
                                    *overrides])


def run_train_py(shards: Path, run_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    """``python train.py`` on the small sample into run_dir (no progress bar), its output captured."""
    return subprocess.run([sys.executable, str(ROOT / "train.py"), f"paths.shards_dir={shards}",
                           f"hydra.run.dir={run_dir}", "callbacks.progress.refresh_rate=0", *SMALL_RUN, *overrides],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)


def eval_config(shards: Path, run_dir: Path, dataset: str, *overrides: str):
    """The evaluate config on the small sample's shards, without wandb or figures unless overridden."""
    if dataset == "nuplan":  # the small sample's one log is in no log split: every scene
        overrides = (f"dataset.maps_root={shards.parent / 'sample' / 'nuplan' / 'maps'}", "logs=null", *overrides)
    return compose_config("evaluate", [
        f"dataset={dataset}", f"paths.shards_dir={shards}", f"paths.run_dir={run_dir}", "wandb.enabled=false",
        "render.figures=0", "render.animations=0", *overrides])


def launch_overrides(shards: Path, run_dir: Path, *overrides: str) -> list[str]:
    """train.py command-line overrides of a multi-process run on the small sample (tiny model, CSV logger, no
    progress bar); every rank writes its ReplicaCheck record under run_dir/replica. The caller sets the run
    folder (hydra.run.dir) and the launcher."""
    return [f"paths.shards_dir={shards}", "logger=csv", "datamodule.global_batch_size=4", "datamodule.sample_stride=25",
            "++trainer.limit_val_batches=1", "callbacks.progress.refresh_rate=0",
            "+callbacks.replica._target_=pipelines.callbacks.replica_check.ReplicaCheck",
            f"+callbacks.replica.out_dir={run_dir / 'replica'}", *TINY_MODEL, *overrides]


def two_rank_run(run_dir: Path) -> list[dict]:
    """The two ranks' ReplicaCheck records, checked to form one 2-rank DDP run: the same step count, identical
    weights, disjoint halves of the data, and one run folder."""
    ranks = [json.loads((run_dir / "replica" / f"replica_rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["world_size"] == ranks[1]["world_size"] == 2
    assert ranks[0]["global_step"] == ranks[1]["global_step"] > 0
    assert ranks[0]["weights_sum"] == ranks[1]["weights_sum"]
    assert ranks[0]["weights_abs_sum"] == ranks[1]["weights_abs_sum"]
    a, b = set(ranks[0]["samples"]), set(ranks[1]["samples"])
    assert a and b and not a & b
    assert not (run_dir / "train_ddp_process_1").exists()
    return ranks

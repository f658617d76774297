"""``python train.py``: train PhysVarMix on the shards of a dataset (Hydra; see conf/train.yaml).

Builds the datamodule, the LightningModule, the logger and callbacks from the config, saves the resolved
config in the run folder, trains, and prints the run folder as the last line.
"""

from __future__ import annotations

import sys
from pathlib import Path

import lightning as L
from hydra.utils import instantiate
from lightning.pytorch.loggers import WandbLogger
from omegaconf import DictConfig, OmegaConf

from pipelines.config import hydra_entry


def resume_from(cfg: DictConfig, run_dir: Path) -> str | None:
    """The checkpoint to resume from: ``ckpt_path`` if given, else (``auto_resume``) the newest of the run
    folder's own last.ckpt and the hpc_ckpt_<n>.ckpt Lightning saves on SLURM's requeue signal, so a requeued
    job rerun into the same folder (SLURM: hydra.run.dir fixed) picks up where it stopped. Nothing else is ever
    loaded."""
    if cfg.ckpt_path is not None:
        if not Path(cfg.ckpt_path).is_file():
            raise FileNotFoundError(f"checkpoint not found: {cfg.ckpt_path}")
        return str(cfg.ckpt_path)
    own = [p for p in [run_dir / "checkpoints" / "last.ckpt", *run_dir.glob("hpc_ckpt_*.ckpt")] if p.is_file()]
    if cfg.get("auto_resume", True) and own:
        newest = max(own, key=lambda p: p.stat().st_mtime)
        print(f"resuming from {newest}", file=sys.stderr)
        return str(newest)
    return None


def train(cfg: DictConfig) -> Path:
    """Train as configured; returns the run folder (``paths.run_dir``)."""
    run_dir = Path(cfg.paths.run_dir)
    L.seed_everything(cfg.seed, workers=True)
    shards = Path(cfg.datamodule.shards_dir)
    if not (shards / cfg.datamodule.train_split).is_dir():
        raise FileNotFoundError(f"no shards at {shards / cfg.datamodule.train_split}: run `make preprocess` first")
    datamodule = instantiate(cfg.datamodule, _convert_="all")
    model = instantiate(cfg.model, _convert_="all")
    logger = instantiate(cfg.logger)
    callbacks = [instantiate(c) for c in cfg.callbacks.values()]
    trainer = instantiate(cfg.trainer, logger=logger, callbacks=callbacks, default_root_dir=str(run_dir))
    if trainer.is_global_zero:
        run_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, run_dir / "config_resolved.yaml", resolve=True)
    trainer.fit(model, datamodule=datamodule, ckpt_path=resume_from(cfg, run_dir))
    if isinstance(logger, WandbLogger) and trainer.is_global_zero:
        logger.experiment.finish()  # flushes the offline run folder (summary, history) before we return
    return run_dir


@hydra_entry("train")
def main(cfg: DictConfig) -> None:
    try:
        run_dir = train(cfg)
    except FileNotFoundError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    print(run_dir)


if __name__ == "__main__":
    main()

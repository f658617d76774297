"""`python -m pipelines.ring_road` (make ring-road): the appendix's ring-road experiment, end to end, on CPU.

Trains every method of `conf/ring_road/method/` with a Lightning Trainer on the same seeded expert stream,
unrolls each from the same seeded starts, and writes rollouts, figures and tables to
outputs/ring_road/<timestamp>/ (printed last; outputs/ring_road/latest points at it).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import lightning as L
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from lightning.pytorch.loggers import CSVLogger
from omegaconf import DictConfig, OmegaConf

from modules.ring_road.policy import RingPolicy
from pipelines.config import hydra_entry
from pipelines.errors import one_line_errors
from pipelines.ring_road.evaluation import closed_loop, radius_errors, start_histories, summarize
from pipelines.ring_road.report import discussion, write_outputs


def train(name: str, method: DictConfig, cfg: DictConfig, run_dir: Path) -> RingPolicy:
    """Fit one method from a fresh seed; its CSV log goes to run_dir/logs/<name>/."""
    L.seed_everything(cfg.seed, verbose=False)
    datamodule = instantiate(OmegaConf.merge(cfg.data, method.get("data", {})))
    module = instantiate(method.module)
    logger = CSVLogger(run_dir, name="logs", version=name)
    trainer = instantiate(cfg.trainer, logger=logger)
    with warnings.catch_warnings():  # the stream is generated in-process: no loader workers to add
        warnings.filterwarnings("ignore", ".*does not have many workers.*")
        trainer.fit(module, datamodule=datamodule)
    return module.eval()


def evaluate(module: RingPolicy, cfg: DictConfig) -> torch.Tensor:
    """Closed-loop poses [R, steps + 1, 3] from the shared seeded starts; sampling seeded per method alike."""
    e = cfg.evaluation
    starts = start_histories(e.radius, e.repetitions, cfg.data.history_steps, e.seed)
    generator = torch.Generator().manual_seed(e.seed)

    def policy(history: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        return module.act(history, radius, generator)

    return closed_loop(policy, starts, e.radius, e.steps)


def run(cfg: DictConfig, run_dir: Path) -> dict:
    """Train, evaluate and write everything for the methods in cfg.methods; returns the results per method."""
    start = time.perf_counter()
    torch.set_num_threads(cfg.threads)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    rollouts, results = {}, {}
    for name, method in cfg.methods.items():
        tic = time.perf_counter()
        module = train(name, method, cfg, run_dir)
        trained = time.perf_counter()
        rollouts[name] = evaluate(module, cfg)
        errors = radius_errors(rollouts[name], cfg.evaluation.radius, cfg.evaluation.threshold)
        results[name] = {
            "label": method.label,
            "metrics": summarize(errors),
            "train_seconds": trained - tic,
            "eval_seconds": time.perf_counter() - trained,
        }
    summary = {
        "seed": cfg.seed,
        "train_steps": cfg.trainer.max_steps,
        "threads": cfg.threads,
        "evaluation": OmegaConf.to_container(cfg.evaluation, resolve=True),
        "wall_seconds": time.perf_counter() - start,
    }
    text = discussion(results, cfg.evaluation.radius, cfg.evaluation.threshold)
    write_outputs(run_dir, rollouts, results, summary, text)
    return results


def link_latest(run_dir: Path) -> None:
    """Point <parent>/latest at run_dir (relative, replaced atomically)."""
    link = run_dir.parent / "latest"
    tmp = run_dir.parent / f".latest.{run_dir.name}"
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(run_dir.name)
    tmp.replace(link)


@hydra_entry("ring_road/main")
def main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    with one_line_errors():
        run(cfg, run_dir)
    link_latest(run_dir)
    print(run_dir)


if __name__ == "__main__":
    main()

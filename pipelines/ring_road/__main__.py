"""`python -m pipelines.ring_road` (make ring-road): the appendix's ring-road experiment, end to end, on CPU.

Trains every method of `conf/ring_road/method/` with a Lightning Trainer on the same seeded expert stream,
unrolls each from the same seeded starts, and writes rollouts, figures and tables to
outputs/ring_road/<timestamp>/ (printed last; outputs/ring_road/latest points at it).
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from core.config import hydra_entry
from core.errors import one_line_errors
from pipelines.ring_road.evaluation import radius_errors, summarize
from pipelines.ring_road.methods import evaluate, train
from pipelines.ring_road.report import discussion, write_outputs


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

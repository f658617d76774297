"""``python -m pipelines.tools.step_ab [overrides] --a OVERRIDE... --b OVERRIDE... [--steps N]``: two training
set-ups timed step by step in one process, on the same batches, alternating.

On a machine shared with other jobs, two runs one after the other see different loads (10-20 % on every row of a
profile); alternating the two set-ups step by step in one process gives both the same conditions, so their
ratio holds where their absolute times do not. Each side is the model of the composed ``train`` config with its
overrides, the same initial weights (B loads A's state dict), its own AdamW; a step is forward (the module's
``training_step``), backward and the optimiser step, timed as the process's CPU time. One warm-up step each is not
timed. Writes ``outputs/bench/step_ab.json`` and prints the per-step milliseconds and the ratio B / A.
docs/training.md, "Where a training step goes".
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import warnings
from pathlib import Path

import lightning as L
import torch

from core.atomic import write_text_atomic
from core.config import compose_config

OUT = Path("outputs/bench/step_ab.json")


def build_side(overrides: list[str]):
    """(config, module) of the ``train`` config with ``overrides``, seeded as train.py seeds."""
    from pipelines.cpu_runtime import use_threads
    from pipelines.training import build

    cfg = compose_config("train", [*overrides, "paths.run_dir=outputs/bench/step_ab_run"])
    use_threads(cfg.get("threads"))  # as train.py, before the first operation
    L.seed_everything(cfg.seed, workers=True)
    return cfg, build(cfg.model, _convert_="all")


def timed_step(module: L.LightningModule, optimiser: torch.optim.Optimizer, batch: dict) -> float:
    """CPU seconds of one forward, backward and AdamW step."""
    start = time.process_time()
    out = module.training_step(batch, 0)
    (out["loss"] if isinstance(out, dict) else out).backward()
    optimiser.step()
    optimiser.zero_grad(set_to_none=True)
    return time.process_time() - start


def training_batches(cfg, count: int) -> list[dict]:
    """The first ``count`` training batches of the config's datamodule."""
    from pipelines.training import build

    datamodule = build(cfg.datamodule, _convert_="all")
    datamodule.setup("fit")
    loader = iter(datamodule.train_dataloader())
    return [next(loader) for _ in range(count)]


def compare(common: list[str], a: list[str], b: list[str], steps: int) -> dict:

    cfg, module_a = build_side([*common, *a])
    _, module_b = build_side([*common, *b])
    module_b.load_state_dict(module_a.state_dict())
    batches = training_batches(cfg, steps + 1)
    sides = {"a": module_a, "b": module_b}
    optimisers = {k: torch.optim.AdamW(m.parameters(), lr=1e-3) for k, m in sides.items()}
    times: dict[str, list[float]] = {"a": [], "b": []}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log outside a Trainer
        for key, module in sides.items():
            module.train()
            timed_step(module, optimisers[key], batches[0])
        for batch in batches[1:]:
            for key, module in sides.items():
                times[key].append(timed_step(module, optimisers[key], batch))
    ms = {k: 1000 * statistics.fmean(v) for k, v in times.items()}
    return {"overrides": common, "a": a, "b": b, "threads": torch.get_num_threads(), "timed_steps": steps,
            "step_cpu_ms": {k: round(v, 1) for k, v in ms.items()},
            "ratio_b_over_a": round(ms["b"] / ms["a"], 3),
            "per_step_ratio_range": [round(min(tb / ta for ta, tb in zip(times["a"], times["b"], strict=True)), 3),
                                     round(max(tb / ta for ta, tb in zip(times["a"], times["b"], strict=True)), 3)]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.step_ab", description=__doc__)
    parser.add_argument("overrides", nargs="*", help="train config overrides both sides share")
    parser.add_argument("--a", nargs="+", default=[], help="overrides of side A (the baseline)")
    parser.add_argument("--b", nargs="+", default=[], help="overrides of side B")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per side")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    report = compare(args.overrides, args.a, args.b, args.steps)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.out, json.dumps(report, indent=1) + "\n")
    print(f"A {report['step_cpu_ms']['a']} ms/step, B {report['step_cpu_ms']['b']} ms/step: B/A "
          f"{report['ratio_b_over_a']} (per step {report['per_step_ratio_range'][0]}-"
          f"{report['per_step_ratio_range'][1]}), {report['timed_steps']} steps, {report['threads']} thread(s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

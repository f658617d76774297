"""``python -m pipelines.tools.profile_step [overrides] [--steps N]``: where a training step's wall time goes.

Trains through Lightning exactly as train.py builds the run (datamodule, module, logger, callbacks, trainer from
the composed ``train`` config, Hydra-style overrides), with timers around the model's parts added from outside
(forward hooks, wrapped callables: the results are unchanged), and reports per step the loader (window building,
collation), the forward of each model part, the loss, backward, the optimiser and Lightning's own share; then
the per-run overheads (fit set-up with its sanity validation, one validation pass, the BEV figures, the checkpoint
saves), measured once at the run's end and expressed per 1000 steps; and the step's FLOPs against this machine's
float32 matmul peak, measured in the same process. Writes ``outputs/bench/profile_step_<size>.json`` (size: the
``size=`` choice, else ``paper``) and prints a table. docs/training.md, "Where a training step goes".
"""

from __future__ import annotations

import os

# Read once, when torch loads its OpenMP runtime, so set before the imports below: threads that sleep at a
# barrier instead of spinning (as train.py; an OMP_WAIT_POLICY in the environment wins).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import shutil
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.profilers import Profiler
from omegaconf import open_dict

OUT = Path("outputs/bench")


class PhaseProfiler(Profiler):
    """Lightning's profiler interface, recording each action's total seconds and calls per phase of the run
    (``begin``: set-up, sanity, warm-up, train, closing); our own timers use the same ``profile(name)``."""

    def __init__(self) -> None:
        super().__init__()
        self.totals: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.calls: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.walls: dict[str, float] = defaultdict(float)
        self.open: dict[str, float] = {}
        self.phase, self.since = "setup", time.perf_counter()

    def begin(self, phase: str) -> None:
        now = time.perf_counter()
        self.walls[self.phase] += now - self.since
        self.phase, self.since = phase, now

    def start(self, action_name: str) -> None:
        self.open[action_name] = time.perf_counter()

    def stop(self, action_name: str) -> None:
        started = self.open.pop(action_name, None)
        if started is not None:
            self.totals[self.phase][action_name] += time.perf_counter() - started
            self.calls[self.phase][action_name] += 1


class Phases(L.Callback):
    """Moves the profiler through the run: the sanity validation, ``warmup`` untimed steps, the timed steps, and
    everything after the last one (its validation, figures and checkpoints)."""

    def __init__(self, profiler: PhaseProfiler, warmup: int, steps: int) -> None:
        self.profiler, self.warmup, self.steps = profiler, warmup, steps

    def on_sanity_check_start(self, trainer, pl_module) -> None:
        self.profiler.begin("sanity")

    def on_train_start(self, trainer, pl_module) -> None:
        self.profiler.begin("warmup" if self.warmup else "train")

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.warmup:
            self.profiler.begin("train")
        if trainer.global_step == self.steps:
            self.profiler.begin("closing")


def timed(fn: Callable, name: str, profiler: PhaseProfiler) -> Callable:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with profiler.profile(name):
            return fn(*args, **kwargs)

    return wrapper


# Model parts timed in the forward pass: (row, attribute path under the LightningModule).
MODULE_PARTS = (("scene encoder", "model.scene_encoder"), ("causal network", "model.causal_network"),
                ("mixture head", "model.head"), ("loss", "criterion"))
CALLABLE_PARTS = (("NMS sampling", "model.sampler"), ("sector", "model.sector"), ("MPC solve + implicit step",
                                                                                    "model.mpc.smooth"))


def _resolve(root: Any, path: str) -> tuple[Any, str, Any]:
    *parents, name = path.split(".")
    for part in parents:
        root = getattr(root, part, None)
    return root, name, getattr(root, name, None)


def instrument(module: L.LightningModule, datamodule: L.LightningDataModule, logger: Any,
               profiler: PhaseProfiler) -> None:
    """Timers around the model's parts (forward hooks, wrapped callables), the log calls, the logger's writes and
    the training loader's collation; none changes a result."""
    for row, path in MODULE_PARTS:
        _, _, part = _resolve(module, path)
        if isinstance(part, torch.nn.Module):
            part.register_forward_pre_hook(lambda m, args, row=row: profiler.start(row))
            part.register_forward_hook(lambda m, args, out, row=row: profiler.stop(row))
    for row, path in CALLABLE_PARTS:
        owner, name, part = _resolve(module, path)
        if part is not None:
            setattr(owner, name, timed(part, row, profiler))
    module.log = timed(module.log, "log calls", profiler)
    if logger is not None:
        logger.log_metrics, logger.save = (timed(logger.log_metrics, "logger writes", profiler),
                                           timed(logger.save, "logger writes", profiler))
    make_loader = datamodule.train_dataloader

    def train_dataloader():
        loader = make_loader()
        loader.collate_fn = timed(loader.collate_fn, "collate", profiler)  # in this process only with 0 workers
        return loader

    datamodule.train_dataloader = train_dataloader


def _sum(totals: dict[str, float], match: Callable[[str], bool]) -> float:
    return sum(v for k, v in totals.items() if match(k))


def step_rows(totals: dict[str, float], wall: float) -> dict[str, float]:
    """Seconds of the timed steps by row; the rows add up to ``wall``."""
    loader = _sum(totals, lambda k: k.endswith(".train_dataloader_next"))
    forward = _sum(totals, lambda k: k.endswith(".training_step") and k.startswith("[Strategy]"))
    backward = _sum(totals, lambda k: k.endswith(".backward") and k.startswith("[Strategy]"))
    optimiser = _sum(totals, lambda k: k.endswith((".optimizer_step", ".lr_scheduler_step"))
                     and k.startswith("[LightningModule]")) - forward - backward
    parts = {row: totals.get(row, 0.0) for row, _ in (*MODULE_PARTS, *CALLABLE_PARTS)}
    rows = {"loader: windows (read + build)": loader - totals.get("collate", 0.0),
            "loader: collate": totals.get("collate", 0.0),
            **{f"forward: {k}": v for k, v in parts.items()}, "forward: log calls": totals.get("log calls", 0.0)}
    rows["forward: rest"] = forward - sum(parts.values()) - totals.get("log calls", 0.0)
    rows |= {"backward": backward, "optimiser (clip, AdamW, schedule)": optimiser,
             "callbacks (per-step hooks)": _sum(totals, lambda k: k.startswith("[Callback]")
                                                and k.endswith((".on_train_batch_start", ".on_train_batch_end"))),
             "logger writes": totals.get("logger writes", 0.0)}
    rows["Lightning loop, rest"] = wall - sum(rows.values())
    return rows


def closing_rows(totals: dict[str, float], wall: float) -> dict[str, float]:
    """Seconds of the run's end: one validation pass, its BEV figures, the checkpoint saves, the rest."""
    rows = {"validation pass": _sum(totals, lambda k: k.endswith((".val_next", ".validation_step"))
                                    or (k.startswith("[LightningModule]") and k.endswith(".on_validation_epoch_end"))),
            "BEV figures": _sum(totals, lambda k: k.startswith("[Callback]ValidationBEV")),
            "checkpoint saves": totals.get("save_checkpoint", 0.0)}
    rows["rest (metrics, end of fit)"] = wall - sum(rows.values())
    return rows


def fit(cfg, steps: int, warmup: int) -> tuple[PhaseProfiler, L.LightningModule, Any, float]:
    """Train ``steps`` steps as train.py would, validating once after the last; returns the profiler, the module,
    the datamodule and the fit's wall seconds."""
    from pipelines.cpu_runtime import keep_freed_memory, use_threads
    from pipelines.training import build, harmless_warnings_filtered

    use_threads(cfg.get("threads"))  # as pipelines.training.train does
    keep_freed_memory()
    profiler = PhaseProfiler()
    datamodule = build(cfg.datamodule, _convert_="all")
    module = build(cfg.model, _convert_="all")
    logger = build(cfg.logger)
    instrument(module, datamodule, logger, profiler)
    callbacks = [*(build(c) for c in cfg.callbacks.values()), Phases(profiler, warmup, steps)]
    trainer = build(cfg.trainer, logger=logger, callbacks=callbacks, default_root_dir=cfg.paths.run_dir,
                    profiler=profiler)
    start = time.perf_counter()
    with harmless_warnings_filtered(resuming=False):
        trainer.fit(module, datamodule=datamodule)
    profiler.begin("done")
    return profiler, module, datamodule, time.perf_counter() - start


def profile(overrides: list[str], steps: int, warmup: int, run_dir: Path) -> dict:
    from core.config import compose_config
    from pipelines.tools.bench import matmul_peak_flops
    from pipelines.tools.gpu_check import step_flops

    cfg = compose_config("train", [*overrides, f"paths.run_dir={run_dir}"], return_hydra_config=True)
    size = cfg.hydra.runtime.choices.get("size") or "paper"
    val_every = int(cfg.trainer.val_check_interval)
    with open_dict(cfg):
        del cfg["hydra"]
        cfg.trainer.max_steps, cfg.trainer.val_check_interval = steps, steps
    shutil.rmtree(run_dir, ignore_errors=True)  # the profiled run starts afresh, as train.py's would
    L.seed_everything(cfg.seed, workers=True)
    profiler, module, datamodule, fit_s = fit(cfg, steps, warmup)
    timed_steps = steps - warmup
    train = step_rows(profiler.totals["train"], profiler.walls["train"])
    closing = closing_rows(profiler.totals["closing"], profiler.walls["closing"])
    once = {"set-up (build, fit start)": profiler.walls["setup"], "sanity validation": profiler.walls["sanity"]}
    step_s = profiler.walls["train"] / timed_steps
    compute_s = sum(v for k, v in train.items() if k.startswith(("forward", "backward", "optimiser"))) / timed_steps
    batch = next(iter(datamodule.train_dataloader()))
    flops = step_flops(module, batch, torch.device("cpu"), dtype=None)
    peak = matmul_peak_flops()
    validations = 1000 / val_every
    per_1000 = {"steps": 1000 * step_s, "validation passes": validations * closing["validation pass"],
                "BEV figures": validations * closing["BEV figures"],
                "checkpoint saves": validations * closing["checkpoint saves"],
                "logging (log calls, logger writes)": 1000 / timed_steps * (train["forward: log calls"]
                                                                             + train["logger writes"]),
                "once per run (set-up, sanity validation)": sum(once.values())}
    per_1000["total"] = sum(v for k, v in per_1000.items() if not k.startswith("logging"))
    batch_size = int(batch["frame_mask"].shape[0])
    return {
        "size": size, "overrides": overrides, "threads": torch.get_num_threads(),
        "num_workers": int(cfg.datamodule.num_workers), "batch": batch_size, "params": sum(
            p.numel() for p in module.parameters()), "steps": steps, "timed_steps": timed_steps,
        "step_ms": round(1000 * step_s, 1), "samples_per_s": round(batch_size / step_s, 2),
        "per_step_ms": {k: round(1000 * v / timed_steps, 2) for k, v in train.items()},
        "per_step_share": {k: round(v / profiler.walls["train"], 4) for k, v in train.items()},
        "closing_s": {k: round(v, 3) for k, v in closing.items()},
        "checkpoint_saves_at_the_end": profiler.calls["closing"].get("save_checkpoint", 0),
        "validation_batches": int(cfg.trainer.limit_val_batches), "validate_every_steps": val_every,
        "once_per_run_s": {k: round(v, 2) for k, v in once.items()},
        "per_1000_steps_s": {k: round(v, 1) for k, v in per_1000.items()}, "fit_s": round(fit_s, 1),
        "step_gflop": round(flops / 1e9, 3), "matmul_peak_gflop_per_s": round(peak / 1e9, 1),
        "flop_fraction_of_peak": round(flops / step_s / peak, 4),
        "flop_fraction_of_peak_compute_only": round(flops / compute_s / peak, 4),
    }


def table(report: dict) -> str:
    """The per-step rows (ms, share) and the per-1000-step overheads, as text."""
    lines = [f"{report['size']}: {report['step_ms']} ms/step, {report['samples_per_s']} samples/s (batch "
             f"{report['batch']}, {report['threads']} threads, {report['num_workers']} loader workers, "
             f"{report['timed_steps']} timed steps); {report['step_gflop']} GFLOP/step, "
             f"{100 * report['flop_fraction_of_peak']:.1f} % of the {report['matmul_peak_gflop_per_s']} GFLOP/s "
             f"matmul peak ({100 * report['flop_fraction_of_peak_compute_only']:.1f} % of the compute part)"]
    lines += [f"  {k:<40} {v:9.1f} ms  {100 * report['per_step_share'][k]:5.1f} %"
              for k, v in report["per_step_ms"].items()]
    lines.append("per 1000 steps (s):")
    lines += [f"  {k:<40} {v:9.1f}" for k, v in report["per_1000_steps_s"].items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.profile_step",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=40, help="training steps (the first --warmup are not timed)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    parser.add_argument("--run-dir", default="outputs/bench/profile_run", help="the profiled run's folder")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the train config (experiment=sample_cpu)")
    args = parser.parse_args(argv)
    if not 0 <= args.warmup < args.steps:
        parser.error("--warmup must be from 0 to --steps - 1")
    report = profile(args.overrides, args.steps, args.warmup, Path(args.run_dir))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"profile_step_{report['size']}.json").write_text(json.dumps(report, indent=1) + "\n")
    print(table(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``make gpu-check`` (``python -m pipelines.tools.gpu_check``): the cluster path on one GPU, in a few minutes.

Generates a small Lyft sample and its shards in a temporary folder, trains the paper-size model for a few
steps with ``trainer=gpu`` through train.py's own code (bf16-mixed, clipping, a validation pass), evaluates
the checkpoint closed-loop on a few scenes through evaluate.py (bf16), measures the data loader with 10
workers, the FLOPs of a training step and the GPU's bf16 matmul peak, and prints one JSON line. Without a
GPU, or with a package missing, it stops with one line. ``--cpu`` runs the same check on the CPU (the tests
do, with a tiny model passed as Hydra overrides).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

# Imported by the sample generator, preprocessing, train.py and evaluate.py; GPU images often lack the first six.
REQUIRED = ("hydra", "omegaconf", "zarr", "wandb", "shapely", "pyogrio", "lightning", "torchmetrics", "pyarrow",
            "pandas", "scipy", "matplotlib")


def preflight(cpu: bool) -> str | None:
    """Why the check cannot run here (one line), or None."""
    if not cpu and not torch.cuda.is_available():
        return "no CUDA GPU visible (torch.cuda.is_available() is False): run make gpu-check on a GPU node"
    missing = [name for name in REQUIRED if importlib.util.find_spec(name) is None]
    if missing:
        return (f"missing Python packages: {', '.join(missing)} (make gpu-check installs them from the wheels of "
                "make gpu-wheels; see docs/training.md)")
    return None


def compose(config: str, overrides: list[str]):
    """The tree's config (imported here: Hydra may be missing until preflight has said so)."""
    from core.config import compose_config

    return compose_config(config, overrides)


def make_shards(work: Path, scenes: int) -> Path:
    """A Lyft sample of ``scenes`` training and 2 validation scenes, converted to shards under ``work``."""
    from pipelines.preprocess.driver import run
    from pipelines.sample.generate import SampleOptions, generate

    generate(SampleOptions(lyft_train_scenes=scenes, lyft_validate_scenes=2, nuplan_logs=1, nuplan_scenes_per_log=5,
                           out=work / "sample"), progress=False)
    cfg = compose("preprocess", ["dataset=lyft", f"dataset.root={work / 'sample' / 'lyft'}",
                                 f"out_dir={work / 'shards'}", "progress=false", "num_workers=4"])
    if run(cfg) != 0:
        raise RuntimeError(f"preprocessing the check's sample failed (see {work})")
    return work / "shards"


def loader_rate(datamodule, seconds: float) -> float:
    """Training samples/s of the datamodule's loader, after its first batch (worker start-up excluded)."""
    batches = iter(datamodule.train_dataloader())
    first = next(batches)
    count, start = 0, time.perf_counter()
    for batch in batches:
        count += len(batch["sample_id"])
        if time.perf_counter() - start > seconds:
            break
    return (count or len(first["sample_id"])) / (time.perf_counter() - start)


def step_flops(module, batch: dict, device: torch.device, dtype: torch.dtype | None = torch.bfloat16) -> int:
    """FLOPs of one training step (forward and backward) of the module on one batch, under ``dtype`` autocast
    (None: none, float32)."""
    from torch.utils.flop_counter import FlopCounterMode

    module.to(device).train()
    module.log_dict = lambda *args, **kwargs: None  # outside a Trainer
    batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
    with FlopCounterMode(display=False) as counter, torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
        loss, _ = module._step(batch, "gpu_check")  # noqa: SLF001 - the LightningModule's own training computation
        loss.backward()
    return counter.get_total_flops()


def significant(value: float) -> float:
    """Three significant digits: FLOP figures span orders of magnitude (a tiny CPU test model, an H100)."""
    return float(f"{value:.3g}")


def check(args: argparse.Namespace) -> dict:
    from hydra.utils import instantiate

    from pipelines.evaluation import evaluate
    from pipelines.registry import load_checkpoint
    from pipelines.tools.bench import matmul_peak_flops
    from pipelines.training import train

    device = torch.device("cpu" if args.cpu else "cuda")
    device_fields = ["trainer.accelerator=cpu"] if args.cpu else []
    wall = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="gpu-check-", dir=args.work_dir))
    shards = make_shards(work, args.scenes)
    run_dir = work / "train"
    cfg = compose("train", ["trainer=gpu", *device_fields, f"paths.shards_dir={shards}", f"paths.run_dir={run_dir}",
                            "logger=csv", f"datamodule.global_batch_size={args.batch}", "datamodule.sample_stride=1",
                            f"datamodule.num_workers={args.workers}", f"datamodule.pin_memory={not args.cpu}",
                            f"++trainer.max_steps={args.steps}", f"++trainer.val_check_interval={args.steps}",
                            "++trainer.limit_val_batches=2", "callbacks.progress.refresh_rate=0",
                            "+callbacks.timer._target_=pipelines.callbacks.step_timer.StepTimer",
                            f"+callbacks.timer.out={work / 'steps.json'}", *args.overrides])
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    train(cfg)
    peak_memory = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else None
    steps = json.loads((work / "steps.json").read_text())
    step_s = statistics.median(steps[min(3, len(steps) - 1):])  # the first steps warm up kernels and caches
    datamodule = instantiate(cfg.datamodule, _convert_="all")
    loader_samples_per_s = loader_rate(datamodule, args.loader_seconds)
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    flops = step_flops(load_checkpoint(ckpt, device), next(iter(datamodule.train_dataloader())), device)
    peak = matmul_peak_flops(device=device, dtype=torch.bfloat16, size=8192 if device.type == "cuda" else 512)
    eval_cfg = compose("evaluate", [f"ckpt={ckpt}", "trainer=gpu", *device_fields, f"paths.shards_dir={shards}",
                                    f"paths.run_dir={work / 'evaluate'}", "split=train", f"num_scenes={args.scenes}",
                                    f"simulation.horizon_s={args.eval_horizon_s}", "wandb.enabled=false",
                                    "render.figures=0", "render.animations=0"])
    start = time.perf_counter()
    evaluate(eval_cfg)
    report = json.loads((work / "evaluate" / "report.json").read_text())
    train_rate = args.batch / step_s
    return {
        "device": torch.cuda.get_device_name() if device.type == "cuda" else "cpu", "torch": torch.__version__,
        "precision": cfg.trainer.precision, "params": report["num_params"],
        "batch": args.batch, "train_steps": len(steps), "train_step_s": round(step_s, 4),
        "train_samples_per_s": round(train_rate, 1),
        "peak_memory_gib": None if peak_memory is None else round(peak_memory, 2),
        "step_gflop": significant(flops / 1e9), "achieved_tflop_per_s": significant(flops / step_s / 1e12),
        "bf16_matmul_peak_tflop_per_s": round(peak / 1e12, 2),
        "flop_fraction_of_peak": significant(flops / step_s / peak),
        "loader_workers": args.workers, "loader_samples_per_s": round(loader_samples_per_s, 1),
        "loader_keeps_gpu_fed": loader_samples_per_s >= train_rate,
        "eval_precision": report["precision"], "eval_scenes": report["num_scenes"],
        "eval_scene_steps_per_s": round(report["scene_steps_per_s"], 2),
        "eval_s": round(time.perf_counter() - start, 1), "wall_s": round(time.perf_counter() - wall, 1),
        "work_dir": str(work),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30, help="training steps (the first 3 are not timed)")
    parser.add_argument("--batch", type=int, default=32, help="samples per step (the paper: 32 per GPU)")
    parser.add_argument("--workers", type=int, default=10, help="data loader workers")
    parser.add_argument("--scenes", type=int, default=4, help="Lyft training scenes generated (and evaluated)")
    parser.add_argument("--eval-horizon-s", type=float, default=3.0, help="closed-loop seconds per scene")
    parser.add_argument("--loader-seconds", type=float, default=10.0, help="how long the loader is timed")
    parser.add_argument("--work-dir", default="outputs", help="where the temporary sample, shards and runs go")
    parser.add_argument("--cpu", action="store_true", help="run the check on the CPU (tests)")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the training config (e.g. model sizes)")
    args = parser.parse_args(argv)
    problem = preflight(args.cpu)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 1
    Path(args.work_dir).mkdir(parents=True, exist_ok=True)
    print(json.dumps(check(args)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

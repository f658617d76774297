"""``make bench`` (``python -m pipelines.tools.bench``): run every benchmark, print one JSON line each and write
them to ``outputs/bench/``.

Figures are measured on the built-in sample in this process; where a published baseline exists (l5kit's
~180 samples/s per core) the ratio is reported too, since this machine is shared and absolute times drift.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

OUT = Path("outputs/bench")
L5KIT_SAMPLES_PER_S_PER_CORE = 180.0  # l5kit EgoDatasetVectorized, one core (shared/reference)


def _bytes(paths) -> int:
    total = 0
    for p in paths:
        p = Path(p)
        total += sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size
    return total


def bench_sample(work: Path) -> dict:
    """Seconds to simulate and write the default sample, and its size on disk."""
    from pipelines.sample.generate import SampleOptions, generate

    start = time.perf_counter()
    timings = generate(SampleOptions(out=work / "sample"), progress=False)
    total = time.perf_counter() - start
    sizes = {f"{name}_bytes": _bytes([work / "sample" / name]) for name in ("lyft", "nuplan")}
    return {"total_s": round(total, 2), **{k: round(v, 2) for k, v in timings.items()}, **sizes}


def bench_preprocess(work: Path) -> dict:
    """Conversion frames/s (one worker), shard vs source bytes per frame, and read-back rates, on the sample.

    The sample converts in seconds, mostly start-up, so its conversion rate is a quick check, not a figure:
    the rates at scale (1x-4x of 200 Lyft scenes + 24 nuPlan logs) are ``python -m
    pipelines.tools.preprocess_bench``, which ``make bench`` runs after this module (``QUICK=1`` skips it)."""
    from core.config import compose_config
    from core.contract import InputSpec
    from pipelines.datasets.adapter import make_adapter
    from pipelines.features import build_sample
    from pipelines.preprocess.driver import run
    from pipelines.preprocess.shard_reader import load_maps, part_names, read_part

    out = {}
    for name in ("lyft", "nuplan"):
        cfg = compose_config("preprocess", [f"dataset={name}", f"dataset.root={work / 'sample' / name}",
                                                f"out_dir={work / 'shards'}", "progress=false", "num_workers=1"])
        start = time.perf_counter()
        run(cfg)
        convert_s = time.perf_counter() - start
        root = work / "shards" / name
        splits = [d for d in root.iterdir() if d.is_dir() and not d.name.startswith("_") and d.name != "maps"]
        frames = sum(json.loads((d / "manifest.json").read_text())["frames"] for d in splits)
        dataset = make_adapter(OmegaConf.to_container(cfg.dataset, resolve=True),
                               OmegaConf.to_container(cfg.features, resolve=True))
        source = _bytes([p for s in [*cfg.dataset.splits, "maps"] for p in dataset.sources(s)])
        shards = _bytes([root / s.name for s in splits] + [root / "maps"])
        maps = load_maps(root, cfg.features.lane_points, cfg.features.crosswalk_points)
        start = time.perf_counter()
        scenes = [s for d in splits for n in part_names(d) for _, _, s in read_part(d, n, maps)]
        read_s = time.perf_counter() - start
        rng, fcfg = np.random.default_rng(0), InputSpec()
        start, samples = time.perf_counter(), 0
        while time.perf_counter() - start < 3.0:
            scene = scenes[samples % len(scenes)]
            build_sample(scene, int(rng.integers(scene.num_frames)), fcfg, 2.0, rng)
            samples += 1
        samples_per_s = samples / (time.perf_counter() - start)
        checked_s, plain_s = verification_cost(splits)
        loader_s = read_s + frames / samples_per_s  # an epoch of windows at stride 1: every part read once
        out[name] = {
            "frames": frames,
            "convert_frames_per_s_per_core": round(frames / convert_s, 1),
            "convert_vs_l5kit_per_core": round(frames / convert_s / L5KIT_SAMPLES_PER_S_PER_CORE, 1),
            "source_bytes_per_frame": round(source / frames, 1),
            "shard_bytes_per_frame": round(shards / frames, 1),
            "shard_to_source_ratio": round(shards / source, 3),
            "read_back_frames_per_s": round(frames / read_s, 1),
            "window_samples_per_s_one_core": round(samples_per_s, 1),
            "verify_s": round(checked_s - plain_s, 4),
            "verify_share_of_loader": round((checked_s - plain_s) / loader_s, 4),
        }
    return out


def verification_cost(splits: list[Path], repeats: int = 5) -> tuple[float, float]:
    """Median seconds to read every part of the splits checked (size, sha256, page CRCs: ``read_checked``) and
    plainly (``pq.read_table``), interleaved so that load drifts hit both alike."""
    import pyarrow.parquet as pq

    from pipelines.preprocess.shard_reader import part_names, read_checked, read_manifest
    from pipelines.preprocess.shards import SCENE_TABLES

    parts = [(d, t, n, read_manifest(d).get("digests", {})) for d in splits for n in part_names(d)
             for t in SCENE_TABLES]
    checked, plain = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        for d, t, n, digests in parts:
            read_checked(d, t, n, digests)
        checked.append(time.perf_counter() - start)
        start = time.perf_counter()
        for d, t, n, _ in parts:
            pq.read_table(d / t / n)
        plain.append(time.perf_counter() - start)
    return float(np.median(checked)), float(np.median(plain))


def bench_raster(work: Path, seconds: float = 3.0) -> dict:
    """Raster-perturb's loader in one process (one worker): rasters/s of the rasteriser alone and samples/s of
    the feature builder with the raster (paper size 224 px at 0.5 m; sample_cpu 112 px at 1 m) beside the same
    builder's vector samples/s without it, on the converted Lyft sample."""
    from dataclasses import replace

    from core.config import compose_config
    from core.contract import input_spec
    from core.scene import frames_per_future_step
    from modules.summary import compose_model_config
    from pipelines.features import build_sample, sample_frame
    from pipelines.preprocess.shard_reader import load_maps, part_names, read_part
    from pipelines.raster import rasterise

    features = OmegaConf.to_container(compose_config("preprocess").features, resolve=True)
    split = work / "shards" / "lyft" / "train"
    maps = load_maps(split.parent, features["lane_points"], features["crosswalk_points"])
    scenes = [s for n in part_names(split) for _, _, s in read_part(split, n, maps)]

    def rate(work_one) -> float:
        rng, start, done = np.random.default_rng(0), time.perf_counter(), 0
        while time.perf_counter() - start < seconds:
            scene = scenes[done % len(scenes)]
            work_one(scene, int(rng.integers(scene.num_frames)), rng)
            done += 1
        return round(done / (time.perf_counter() - start), 1)

    out = {}
    for size, overrides in (("paper", []), ("sample_cpu", ["size=sample_cpu"])):
        inputs = OmegaConf.to_container(compose_model_config(["experiment=baseline/raster_perturb", *overrides]).inputs,
                                        resolve=True)
        fc = input_spec(features, inputs, frames_per_future_step(features))
        vector = replace(fc, raster=None)

        def raster_only(scene, t, rng, fc=fc) -> None:
            origin, heading = sample_frame(scene, t, fc)
            rasterise(scene, t, origin, heading, fc.raster)

        with_raster = rate(lambda scene, t, rng, fc=fc: build_sample(scene, t, fc, 0.0, rng))
        without = rate(lambda scene, t, rng, fc=vector: build_sample(scene, t, fc, 0.0, rng))
        out[size] = {"size_px": fc.raster.size_px, "pixel_m": fc.raster.pixel_m, "channels": fc.raster.num_channels,
                     "rasters_per_s_per_worker": rate(raster_only),
                     "raster_samples_per_s_per_worker": with_raster,
                     "vector_samples_per_s_per_worker": without,
                     "raster_sample_cost_vs_vector": round(without / with_raster, 2)}
    return out


def matmul_peak_flops(size: int = 1024, seconds: float = 2.0, device="cpu", dtype=None) -> float:
    """This machine's achievable matmul rate (float32 unless ``dtype``), measured now: the denominator of a FLOP
    fraction. On a GPU the queue is drained before the clock stops (kernels run asynchronously)."""
    import torch

    a, b = (torch.randn(size, size, device=device, dtype=dtype) for _ in range(2))
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    a @ b
    sync()
    start, count = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        a @ b
        count += 1
        if count % 10 == 0:
            sync()
    sync()
    return 2 * size**3 * count / (time.perf_counter() - start)


def bench_training(work: Path) -> dict:
    """Dataloader samples/s (one worker), training samples/s and the FLOP fraction of a training step (CPU)."""
    import torch
    from hydra.utils import instantiate
    from torch.utils.data.dataloader import default_collate
    from torch.utils.flop_counter import FlopCounterMode

    from core.config import compose_config
    from datamodules.shard_datamodule import ShardDataModule
    from modules.summary import compose_model_config

    features = OmegaConf.to_container(compose_config("preprocess").features, resolve=True)
    model_cfg = compose_model_config([])
    inputs = OmegaConf.to_container(model_cfg.inputs, resolve=True)
    dm = ShardDataModule(str(work / "shards" / "lyft"), "train", "validate", features, inputs, global_batch_size=8)
    dataset = dm.window_dataset("train", train=True)
    stream = iter(dataset)
    start, loaded = time.perf_counter(), []
    while time.perf_counter() - start < 5.0:
        loaded.append(next(stream))
    loader_rate = len(loaded) / (time.perf_counter() - start)
    batch = default_collate([{k: v for k, v in s.items() if k != "sample_id"} for s in loaded[:8]])
    module = instantiate(model_cfg, _convert_="all")
    optimiser = module.configure_optimizers()["optimizer"]  # with its schedule: the optimiser alone here

    def step() -> None:
        optimiser.zero_grad()
        loss, _ = module._step(batch, "bench")  # noqa: SLF001 - the LightningModule's own training computation
        loss.backward()
        optimiser.step()

    module.log_dict = lambda *args, **kwargs: None
    step()
    with FlopCounterMode(display=False) as counter:
        step()
    flops = counter.get_total_flops()
    start, steps = time.perf_counter(), 0
    while time.perf_counter() - start < 20.0 or steps < 2:
        step()
        steps += 1
    step_s = (time.perf_counter() - start) / steps
    peak = matmul_peak_flops()
    return {"threads": torch.get_num_threads(), "batch": 8,
            "dataloader_samples_per_s_per_worker": round(loader_rate, 1),
            "train_step_s": round(step_s, 3), "train_samples_per_s": round(8 / step_s, 2),
            "step_gflop": round(flops / 1e9, 2), "achieved_gflop_per_s": round(flops / step_s / 1e9, 2),
            "matmul_peak_gflop_per_s": round(peak / 1e9, 2), "flop_fraction_of_peak": round(flops / step_s / peak, 3)}


def bench_mpc(work: Path) -> dict:
    from pipelines.tools.mpc_bench import run_benchmark

    return run_benchmark()


def bench_closed_loop(work: Path) -> dict:
    """Closed-loop scene-steps/s on CPU (simulation and scoring, one thread) on the sample's 10 Lyft validate scenes
    (whole scenes, as evaluate.py), for a ``size=sample_cpu`` PhysVarMix (untrained, built here: the speed does not
    depend on the weights, the MPC runs a fixed number of iterations), constant velocity and log replay (the
    simulator alone); and the step inputs' cost, batched (``StepBatch``, what the simulator runs) against the
    per-scene ``build_step`` it replaced, in ms per scene-step."""
    import torch
    from hydra.utils import instantiate

    from core.contract import InputSpec
    from modules.summary import compose_model_config
    from pipelines.closed_loop.footprint import EgoFootprint
    from pipelines.closed_loop.policies import CausalWindowPolicy, ConstantVelocityPolicy, LogReplayPolicy
    from pipelines.closed_loop.scenes import load_scenes
    from pipelines.closed_loop.scoring import RolloutScorer
    from pipelines.closed_loop.simulator import Simulator
    from pipelines.features import StepBatch, build_step

    torch.manual_seed(0)
    scenes = load_scenes(work / "shards" / "lyft" / "validate", 20, 13, 0, None, 10)
    model = instantiate(compose_model_config(["size=sample_cpu"]), _convert_="all").model
    simulator = Simulator(InputSpec())

    def timed(policy) -> dict:
        rollout = simulator.run(scenes, policy, seed=0)
        tic = time.perf_counter()
        RolloutScorer(EgoFootprint(4.87, 1.85), 0.1, "lateral").update(rollout)
        wall, steps = rollout.total_s + time.perf_counter() - tic, int(rollout.mask.sum())
        return {"scene_steps": steps, "scene_steps_per_s": round(steps / wall, 1),
                "policy_share": round(rollout.policy_s / wall, 3)}

    arrays, cfg = [s.arrays for s in scenes], InputSpec()
    frames = [np.minimum(t, [a.num_frames - 1 for a in arrays]) for t in range(0, 240, 12)]
    tic = time.perf_counter()
    for t in frames:
        [build_step(a, int(f), cfg) for a, f in zip(arrays, t, strict=True)]
    per_scene = time.perf_counter() - tic
    _, ego = simulator._live(scenes)  # noqa: SLF001 - the batch's ego arrays, as a rollout holds them
    tic = time.perf_counter()
    steps = StepBatch(arrays, cfg)  # once per rollout
    for t in frames:
        steps.step(t, *ego)
    batched = time.perf_counter() - tic
    count = len(frames) * len(arrays)
    return {"threads": torch.get_num_threads(), "scenes": len(scenes), "model": "physvarmix size=sample_cpu, untrained",
            "physvarmix": timed(CausalWindowPolicy(model, 0.2)),
            "constant_velocity": timed(ConstantVelocityPolicy(0.2)), "log_replay": timed(LogReplayPolicy(0.1)),
            "step_inputs_ms_per_scene_step": {"per_scene": round(1e3 * per_scene / count, 3),
                                              "batched": round(1e3 * batched / count, 3),
                                              "speedup": round(per_scene / batched, 2)}}


BENCHMARKS = {"sample": bench_sample, "preprocess": bench_preprocess, "raster": bench_raster,
              "training": bench_training, "mpc": bench_mpc, "closed_loop": bench_closed_loop}


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(prog="python -m pipelines.tools.bench", description=__doc__).parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="bench-"))
    try:
        for name, bench in BENCHMARKS.items():
            line = json.dumps({"benchmark": name, **bench(work)})
            print(line, flush=True)
            (OUT / f"{name}.json").write_text(line + "\n")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

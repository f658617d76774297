"""``python -m pipelines.tools.preprocess_bench`` (part of ``make bench``): preprocessing at scale.

The sample is too small to time a conversion (its marginal time between two and six nuPlan logs is under a
second, so the interpreter's start-up decides the rate). This benchmark generates a set large enough that the
conversion dominates: 1x = 200 Lyft scenes and 24 nuPlan logs of 5 scenes, plus 2x and 4x, into a temporary
folder (deleted afterwards, nothing shipped). The city is simulated once, long enough for the largest size, with
the benchmark split's mechanism (``pipelines.sample.benchmark``: 30 host drives, another traffic seed than the
sample's and the benchmark's); each size is written from it once as a Lyft release (``scenes/train.zarr``, map,
meta.json) and a nuPlan release (``splits/mini/*.db``, the four maps).

Each size is then converted ``--repetitions`` times (generation is not what is measured, so it is done once) by
the real converter, ``python -m pipelines.preprocess``, in a fresh process with a fresh ``out_dir``; ``os.wait4``
gives that process's own peak resident memory (its workers' included: the largest of them). Per dataset and size
the report has the median and min-max of wall seconds, source frames per second per worker (Lyft: rows of the
zarr's ``frames``; nuPlan: ``lidar_pc`` rows of the logs) and the stored frames per second, shard bytes over raw
(release) bytes, peak RSS, and where the wall time went (start-up and planning, map units, scene units,
manifests: from the converter's log line and the files' modification times, no change to the converter); the
growth block gives time(4x)/time(1x) and rss(4x)/rss(1x) beside the data ratio (linear time and flat memory are
the goal), the marginal rate and the fixed cost.

Output: one JSON line per size and one for the growth on stdout, and ``outputs/bench/preprocess_at_scale.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

OUT = Path("outputs/bench")
REPORT_NAME = "preprocess_at_scale.json"
BENCH_SEED = 104729  # the traffic seed of this benchmark's city: neither the sample's (0) nor the benchmark's
DATASETS = ("lyft", "nuplan")
LYFT_SPLIT = "train"  # scenes/train.zarr of each generated Lyft release
NUPLAN_SPLIT = "mini"  # splits/mini/ of each generated nuPlan release
_PLANNED = re.compile(r"^\[(?P<time>[0-9-]+ [0-9:,]+)\].*units in this shard")


@dataclass(frozen=True)
class BenchPlan:
    lyft_scenes: int = 200  # at 1x
    nuplan_logs: int = 24  # at 1x
    nuplan_scenes_per_log: int = 5
    scales: tuple[int, ...] = (1, 2, 4)
    repetitions: int = 3
    workers: int = 1
    seed: int = BENCH_SEED

    def validate(self) -> None:
        from core.errors import InputError
        from pipelines.sample.benchmark import BENCHMARK_SEED
        from pipelines.sample.generate import SampleOptions

        for name in ("lyft_scenes", "nuplan_logs", "repetitions", "workers"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.nuplan_scenes_per_log < 5:
            raise InputError(f"--nuplan-scenes-per-log must be >= 5, got {self.nuplan_scenes_per_log}")
        if not self.scales or min(self.scales) < 1 or list(self.scales) != sorted(set(self.scales)):
            raise InputError(f"--scales must be increasing integers >= 1, got {list(self.scales)}")
        if self.seed in (SampleOptions().seed, BENCHMARK_SEED):
            raise InputError(f"--seed {self.seed} is the sample's or the benchmark split's traffic seed")

    def simulation(self):
        """The benchmark split's city (30 hosts), long enough for the largest size's scenes and logs."""
        from pipelines.sample.benchmark import HOSTS
        from pipelines.sample.generate import LYFT_SCENE_S, NUPLAN_SCENE_S
        from pipelines.sample.simulate import CitySimulationConfig

        top = max(self.scales)
        lyft = math.ceil(top * self.lyft_scenes / HOSTS) * LYFT_SCENE_S
        nuplan = math.ceil(top * self.nuplan_logs / HOSTS) * self.nuplan_scenes_per_log * NUPLAN_SCENE_S
        return CitySimulationConfig(seed=self.seed, duration_s=max(lyft, nuplan) + 1.0, hosts=HOSTS)


@dataclass
class Conversion:
    """One run of the converter on one dataset of one size."""

    wall_s: float
    peak_rss_bytes: int
    stages_s: dict[str, float] = field(default_factory=dict)


def generate(plan: BenchPlan, root: Path) -> dict:
    """Simulate the city once and write every size under ``root/<k>x/{lyft,nuplan}``; returns the seconds.

    Lyft is written at every size (one zarr). nuPlan is written once, at the largest size: a smaller size is its
    first ``k x nuplan_logs`` logs by name and the same maps, hard-linked, which are byte for byte what the writer
    gives for that many logs (its spans and log names are prefixes of the larger set's; tested)."""
    from pipelines.sample.lyft_writer import write_lyft_splits
    from pipelines.sample.nuplan_log_writer import write_nuplan
    from pipelines.sample.simulate import simulate

    start = time.perf_counter()
    city = simulate(plan.simulation())
    timings = {"simulate_s": round(time.perf_counter() - start, 2), "simulated_s": plan.simulation().duration_s}
    for k in plan.scales:
        start = time.perf_counter()
        write_lyft_splits(city, root / f"{k}x" / "lyft", ((LYFT_SPLIT, k * plan.lyft_scenes),))
        timings[f"lyft_{k}x_write_s"] = round(time.perf_counter() - start, 2)
    top = max(plan.scales)
    start = time.perf_counter()
    write_nuplan(city, root / f"{top}x" / "nuplan", top * plan.nuplan_logs, plan.nuplan_scenes_per_log,
                 split=NUPLAN_SPLIT, maps=True)
    timings[f"nuplan_{top}x_write_s"] = round(time.perf_counter() - start, 2)
    for k in plan.scales[:-1]:
        nuplan_subset(root / f"{top}x" / "nuplan", root / f"{k}x" / "nuplan", k * plan.nuplan_logs)
    return timings


def nuplan_logs(release: Path) -> list[Path]:
    return sorted((release / "nuplan-v1.1" / "splits" / NUPLAN_SPLIT).glob("*.db"))


def nuplan_subset(release: Path, target: Path, num_logs: int) -> None:
    """``target``: a nuPlan release of the first ``num_logs`` logs of ``release`` and its maps (hard links)."""
    files = [p for p in (release / "maps").rglob("*") if p.is_file()] + nuplan_logs(release)[:num_logs]
    for path in files:
        link = target / path.relative_to(release)
        link.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(path, link)
        except OSError:  # another filesystem or no hard links: a copy
            shutil.copy2(path, link)


def overrides(name: str, source: Path, out_dir: Path, workers: int) -> list[str]:
    """The converter's command-line overrides for one generated release."""
    args = [f"dataset={name}", f"dataset.root={source}", f"out_dir={out_dir}", f"num_workers={workers}",
            "progress=false"]
    if name == "lyft":
        return [*args, f"dataset.splits=[{LYFT_SPLIT}]"]
    return [*args, f"dataset.splits=[{NUPLAN_SPLIT}]", f"dataset.maps_root={source / 'maps'}"]


def converter_command(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "pipelines.preprocess", *args]


# The converter is started by this small launcher, whose RUSAGE_CHILDREN peak is then the converter's alone: a
# child's ru_maxrss also counts the memory of the process it was forked from (Linux records the pre-exec copy's
# high-water mark), so forking the converter straight from this process would add this process's own RSS.
_LAUNCHER = """import resource, subprocess, sys, time
epoch, start = time.time(), time.perf_counter()
status = subprocess.call(sys.argv[2:])
wall = time.perf_counter() - start
with open(sys.argv[1], "w") as f:
    f.write(f"{wall} {resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024} {epoch}")
sys.exit(status)
"""


def timed_process(cmd: list[str], log_path: Path) -> tuple[float, int, int, float]:
    """Run ``cmd``; (wall seconds, peak RSS in bytes of it and its waited-for children, exit status, the time it
    started: seconds since the epoch)."""
    usage = log_path.with_suffix(".rusage")
    with open(log_path, "wb") as log:
        status = subprocess.call([sys.executable, "-c", _LAUNCHER, str(usage), *cmd], stdout=log,
                                 stderr=subprocess.STDOUT, env=_child_env())
    wall, rss, started = usage.read_text().split()  # Linux: ru_maxrss is in KiB
    return float(wall), int(rss), status, float(started)


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.pop("NUPLAN_DATA_ROOT", None)  # the generated release is named on the command line
    env.pop("NUPLAN_MAPS_ROOT", None)
    return env


def convert(name: str, source: Path, out_dir: Path, workers: int, hydra_dir: Path) -> Conversion:
    """Convert one release into a fresh ``out_dir/<name>`` with the real command line, in a fresh process."""
    if (out_dir / name).exists():
        shutil.rmtree(out_dir / name)
    hydra_dir.mkdir(parents=True, exist_ok=True)
    log_path = hydra_dir / "output.log"
    wall, rss, status, started = timed_process(
        converter_command([*overrides(name, source, out_dir, workers), f"hydra.sweep.dir={hydra_dir}"]), log_path)
    if status != 0:
        tail = log_path.read_text(errors="replace")[-2000:]
        raise RuntimeError(f"the conversion of {source} exited {status}:\n{tail}")
    return Conversion(wall, rss, stages(out_dir / name, hydra_dir, started, started + wall))


def stages(dataset_out: Path, hydra_dir: Path, started: float, ended: float) -> dict[str, float]:
    """Where a conversion's wall time went, from the converter's own traces: its "units in this shard" log line
    (after start-up and planning), the completion records' modification times (one worker converts the units in
    plan order: the maps, then the scene units) and the manifests' (written last, with the sources' sha256).
    Clock resolution is the filesystem's (a few ms); {} when a trace is missing."""
    planned = None
    for log in hydra_dir.rglob("*.log"):
        for line in log.read_text(errors="replace").splitlines():
            m = _PLANNED.match(line)
            if m:
                planned = datetime.strptime(m["time"], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    records = {p.name: p.stat().st_mtime for p in (dataset_out / "_units").glob("*.json")}
    manifests = [p.stat().st_mtime for p in dataset_out.glob("*/manifest.json")]
    maps = [t for name, t in records.items() if name.startswith("map-")]
    if planned is None or not maps or len(maps) == len(records) or not manifests:
        return {}
    maps_done, units_done, manifests_done = max(maps), max(records.values()), max(manifests)
    return {"startup_and_plan_s": round(planned - started, 3), "map_units_s": round(maps_done - planned, 3),
            "scene_units_s": round(units_done - maps_done, 3), "manifests_s": round(manifests_done - units_done, 3),
            "exit_s": round(ended - manifests_done, 3)}


def startup_seconds(hydra_dir: Path) -> tuple[float, int]:
    """The converter's fixed cost: interpreter, imports and config composition (``--cfg job`` prints the
    config and exits before converting anything); (wall seconds, peak RSS bytes)."""
    hydra_dir.mkdir(parents=True, exist_ok=True)
    wall, rss, status, _ = timed_process(converter_command(["--cfg", "job", "dataset=lyft"]),
                                         hydra_dir / "startup.log")
    if status != 0:
        raise RuntimeError(f"python -m pipelines.preprocess --cfg job exited {status}")
    return wall, rss


def source_frames(name: str, source: Path) -> int:
    """Frames of the release, read from it directly: Lyft rows of ``frames``, nuPlan ``lidar_pc`` rows."""
    if name == "lyft":
        import zarr

        return int(zarr.open_group(str(source / "scenes" / f"{LYFT_SPLIT}.zarr"), mode="r")["frames"].shape[0])
    total = 0
    for db in nuplan_logs(source):
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
            total += conn.execute("SELECT COUNT(*) FROM lidar_pc").fetchone()[0]
    return total


def tree_bytes(paths) -> int:
    total = 0
    for p in map(Path, paths):
        total += sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size
    return total


def raw_bytes(name: str, source: Path) -> tuple[int, int]:
    """(release bytes of the converted split and its maps, the split's alone), as the adapter lists its sources."""
    from omegaconf import OmegaConf

    from core.config import compose_config
    from pipelines.datasets.adapter import MAP_SPLIT, make_adapter

    cfg = compose_config("preprocess", overrides(name, source, source.parent / "unused", 1))
    adapter = make_adapter(OmegaConf.to_container(cfg.dataset, resolve=True),
                           OmegaConf.to_container(cfg.features, resolve=True))
    split = tree_bytes(p for s in cfg.dataset.splits for p in adapter.sources(s))
    return split + tree_bytes(adapter.sources(MAP_SPLIT)), split


def shard_bytes(dataset_out: Path) -> tuple[int, int, int]:
    """(bytes of the shards: every split folder and maps/, the scene splits' alone, stored frames). The driver's
    own ``_units/`` records and ``_sources.json`` cache are not shards."""
    folders = [d for d in dataset_out.iterdir() if d.is_dir() and not d.name.startswith("_")]
    scenes = [d for d in folders if d.name != "maps"]
    frames = sum(json.loads((d / "manifest.json").read_text())["frames"] for d in scenes)
    return tree_bytes(folders), tree_bytes(scenes), frames


def spread(values: list[float], digits: int = 3) -> dict:
    return {"median": round(statistics.median(values), digits), "min": round(min(values), digits),
            "max": round(max(values), digits)}


def summarise(name: str, scale: int, plan: BenchPlan, runs: list[Conversion], frames: int, stored: int,
              raw: tuple[int, int], shards: tuple[int, int]) -> dict:
    """One dataset at one size: medians and ranges over the repetitions. Rates are ``frames / wall`` (their
    median is frames over the median wall, their range from the slowest and fastest run)."""
    walls = [r.wall_s for r in runs]
    wall = spread(walls)
    per_worker = frames / plan.workers
    stage_names = sorted({k for r in runs for k in r.stages_s})
    return {
        "scale": scale,
        "scenes": scale * (plan.lyft_scenes if name == "lyft" else plan.nuplan_logs * plan.nuplan_scenes_per_log),
        **({"logs": scale * plan.nuplan_logs} if name == "nuplan" else {}),
        "source_frames": frames,
        "source_frame_unit": "frames" if name == "lyft" else "lidar_pc",
        "stored_frames": stored,
        "wall_s": {**wall, "runs": [round(w, 3) for w in walls]},
        "frames_per_s_per_worker": {"median": round(per_worker / statistics.median(walls), 1),
                                    "min": round(per_worker / max(walls), 1),
                                    "max": round(per_worker / min(walls), 1)},
        "stored_frames_per_s_per_worker": {"median": round(stored / plan.workers / statistics.median(walls), 1),
                                           "min": round(stored / plan.workers / max(walls), 1),
                                           "max": round(stored / plan.workers / min(walls), 1)},
        "raw_bytes": raw[0], "shard_bytes": shards[0], "shard_to_raw_bytes": round(shards[0] / raw[0], 4),
        "scene_raw_bytes": raw[1], "scene_shard_bytes": shards[1],
        "scene_shard_to_raw_bytes": round(shards[1] / raw[1], 4),
        "peak_rss_mb": {**spread([r.peak_rss_bytes / 2**20 for r in runs], 1),
                        "runs": [round(r.peak_rss_bytes / 2**20, 1) for r in runs]},
        "stages_s": {k: spread([r.stages_s[k] for r in runs if k in r.stages_s]) for k in stage_names},
    }


def growth(sizes: list[dict], workers: int = 1) -> dict:
    """Largest size over the smallest, per dataset: the data (source frames), median wall time and median peak
    RSS; ``time_per_frame_ratio`` is 1 for linear time, ``rss_ratio`` 1 for flat memory. The marginal rate is
    the added frames over the added median wall time (per worker), and the fixed cost the smallest size's median
    wall time less its frames at that rate: the line through both sizes."""
    first, last = sizes[0], sizes[-1]
    out = {"from_scale": first["scale"], "to_scale": last["scale"]}
    for name in DATASETS:
        a, b = first[name], last[name]
        data = b["source_frames"] / a["source_frames"]
        time_ratio = b["wall_s"]["median"] / a["wall_s"]["median"]
        stage = {k: round(b["stages_s"][k]["median"] / a["stages_s"][k]["median"], 3)
                 for k in a["stages_s"] if k in b["stages_s"] and a["stages_s"][k]["median"] > 0}
        added_s = b["wall_s"]["median"] - a["wall_s"]["median"]
        marginal = (b["source_frames"] - a["source_frames"]) / added_s if added_s > 0 else None
        out[name] = {"data_ratio": round(data, 4), "time_ratio": round(time_ratio, 4),
                     "time_per_frame_ratio": round(time_ratio / data, 4),
                     "marginal_frames_per_s_per_worker": marginal and round(marginal / workers, 1),
                     "fixed_s": marginal and round(a["wall_s"]["median"] - a["source_frames"] / marginal, 3),
                     "rss_ratio": round(b["peak_rss_mb"]["median"] / a["peak_rss_mb"]["median"], 4),
                     "stage_time_ratios": stage}
    return out


def run_benchmark(plan: BenchPlan, work: Path, emit=print) -> dict:
    """Generate, convert and summarise under ``work``; ``emit`` gets one JSON line per size, then the growth.

    The repetitions are the outer loop (every size and dataset once, then again), so a load change on a shared
    machine falls on all sizes alike rather than on one."""
    plan.validate()
    generation = generate(plan, work / "sources")
    keys = [(k, name) for k in plan.scales for name in DATASETS]
    runs: dict[tuple[int, str], list[Conversion]] = {key: [] for key in keys}
    shards: dict[tuple[int, str], set] = {key: set() for key in keys}
    startups = []
    for r in range(plan.repetitions):
        startups.append(startup_seconds(work / "hydra" / f"startup-{r}"))
        for k, name in keys:
            out_dir = work / f"shards-{k}x"  # the last repetition's shards are left there
            runs[(k, name)].append(convert(name, work / "sources" / f"{k}x" / name, out_dir, plan.workers,
                                           work / "hydra" / f"{name}-{k}x-{r}"))
            shards[(k, name)].add(shard_bytes(out_dir / name))
    sizes = []
    for k in plan.scales:
        entry = {"scale": k}
        for name in DATASETS:
            source = work / "sources" / f"{k}x" / name
            if len(shards[(k, name)]) != 1:  # the converter's output does not depend on the run
                raise RuntimeError(f"{name} {k}x: the shards differ between repetitions: {shards[(k, name)]}")
            total, scenes, stored = next(iter(shards[(k, name)]))
            entry[name] = summarise(name, k, plan, runs[(k, name)], source_frames(name, source), stored,
                                    raw_bytes(name, source), (total, scenes))
        sizes.append(entry)
        emit(json.dumps({"benchmark": "preprocess_at_scale", **_line(entry)}))
    report = {"benchmark": "preprocess_at_scale", "plan": {**asdict(plan), "scales": list(plan.scales)},
              "machine": {"cpus": os.cpu_count(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                          "load_average_at_end": [round(x, 2) for x in os.getloadavg()]},
              "generation_s": generation,
              "startup_s": spread([s[0] for s in startups]),
              "startup_peak_rss_mb": spread([s[1] / 2**20 for s in startups], 1),
              "sizes": sizes}
    if len(sizes) > 1:
        report["growth"] = growth(sizes, plan.workers)
        emit(json.dumps({"benchmark": "preprocess_at_scale", "growth": report["growth"]}))
    return report


def _line(entry: dict) -> dict:
    """The printed line of one size: the headline figures of each dataset."""
    line = {"scale": entry["scale"]}
    for name in DATASETS:
        d = entry[name]
        line[name] = {"source_frames": d["source_frames"],
                      "wall_s": {k: d["wall_s"][k] for k in ("median", "min", "max")},
                      "frames_per_s_per_worker": d["frames_per_s_per_worker"],
                      "shard_to_raw_bytes": d["shard_to_raw_bytes"],
                      "peak_rss_mb": {k: d["peak_rss_mb"][k] for k in ("median", "min", "max")}}
    return line


def parse(argv: list[str] | None) -> tuple[BenchPlan, Path, Path | None]:
    d = BenchPlan()
    p = argparse.ArgumentParser(prog="python -m pipelines.tools.preprocess_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lyft-scenes", type=int, default=d.lyft_scenes, help="Lyft scenes at 1x")
    p.add_argument("--nuplan-logs", type=int, default=d.nuplan_logs, help="nuPlan logs at 1x")
    p.add_argument("--nuplan-scenes-per-log", type=int, default=d.nuplan_scenes_per_log)
    p.add_argument("--scales", type=int, nargs="+", default=list(d.scales), help="sizes as multiples of 1x")
    p.add_argument("--repetitions", type=int, default=d.repetitions, help="conversions of each size")
    p.add_argument("--workers", type=int, default=d.workers, help="the converter's num_workers")
    p.add_argument("--seed", type=int, default=d.seed, help="the generated city's traffic seed")
    p.add_argument("--out", type=Path, default=OUT / REPORT_NAME, help="the JSON report")
    p.add_argument("--work", type=Path, default=None,
                   help="keep the generated releases and shards here (default: a temporary folder, deleted)")
    a = p.parse_args(argv)
    plan = BenchPlan(a.lyft_scenes, a.nuplan_logs, a.nuplan_scenes_per_log, tuple(a.scales), a.repetitions,
                     a.workers, a.seed)
    return plan, a.out, a.work


def main(argv: list[str] | None = None) -> int:
    from core.errors import InputError, print_error

    plan, out, keep = parse(argv)
    try:
        plan.validate()
    except InputError as err:
        return print_error(err)
    work = keep or Path(tempfile.mkdtemp(prefix="preprocess-bench-"))
    try:
        report = run_benchmark(plan, work, emit=lambda line: print(line, flush=True))
    finally:
        if keep is None:
            shutil.rmtree(work, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

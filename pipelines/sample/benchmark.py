"""``python -m pipelines.sample.benchmark`` (``make benchmark-data``): the benchmark splits beside the sample.

Ten validation scenes give a rate a standard error of 13-16 points, too wide to rank planners. The benchmark
splits are large (Lyft ``scenes/test.zarr``, 500 scenes; nuPlan ``splits/test/``, 60 logs of 5 scenes) and their
traffic comes from a city simulated with another seed than the sample's, so no track, host drive or scene of
training is in them; the maps are the sample's (the road network does not depend on the seed, checked here
byte for byte). The files are the release formats, so ``make preprocess`` with ``dataset.splits=[test]``
converts them and ``evaluate.py eval_split=benchmark`` drives them (docs/evaluation.md).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from core.errors import InputError, print_error
from pipelines.sample.generate import LYFT_SCENE_S, NUPLAN_SCENE_S, SampleOptions
from pipelines.sample.lyft_writer import lyft_map_bytes, write_lyft_splits
from pipelines.sample.nuplan_log_writer import write_nuplan
from pipelines.sample.simulate import CitySimulationConfig, simulate

BENCHMARK_SEED = 7919  # the traffic seed of the benchmark city; the sample's is SampleOptions.seed
TEST_SPLIT = "test"  # Lyft: scenes/test.zarr (a file name of the release); nuPlan: splits/test/
HOSTS = 30  # more host drives than the sample's 6: the 500 scenes need 17 spans per host, not 84


@dataclass(frozen=True)
class BenchmarkOptions:
    lyft_scenes: int = 500
    nuplan_logs: int = 60
    nuplan_scenes_per_log: int = 5
    seed: int = BENCHMARK_SEED
    out: Path = SampleOptions().out

    def validate(self) -> None:
        """One line naming the option that cannot give a benchmark."""
        if self.seed == SampleOptions().seed:
            raise InputError(f"--seed {self.seed} is the sample's traffic seed: the benchmark must not share it")
        for name in ("lyft_scenes", "nuplan_logs"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.nuplan_scenes_per_log < 5:
            raise InputError(f"--nuplan-scenes-per-log must be >= 5 (the devkit's scenario query), "
                             f"got {self.nuplan_scenes_per_log}")
        for marker in (self.out / "lyft" / "semantic_map" / "semantic_map.pb",
                       self.out / "nuplan" / "maps" / "nuplan-maps-v1.0.json"):
            if not marker.is_file():
                raise InputError(f"{marker} is missing: the benchmark goes beside the sample (run make sample)")

    def simulation(self) -> CitySimulationConfig:
        """Just long enough for every host to drive its share of the Lyft scenes and the nuPlan logs."""
        lyft = math.ceil(self.lyft_scenes / HOSTS) * LYFT_SCENE_S
        nuplan = math.ceil(self.nuplan_logs / HOSTS) * self.nuplan_scenes_per_log * NUPLAN_SCENE_S
        return CitySimulationConfig(seed=self.seed, duration_s=max(lyft, nuplan) + 1.0, hosts=HOSTS)


def write_benchmark(options: BenchmarkOptions, progress: bool = True) -> dict[str, float]:
    """Simulate the benchmark city and write its Lyft and nuPlan test splits; returns the seconds per stage."""
    options.validate()
    timings = {}
    start = time.perf_counter()
    city = simulate(options.simulation(), progress=progress)
    timings["simulate_s"] = time.perf_counter() - start
    lyft_map = options.out / "lyft" / "semantic_map" / "semantic_map.pb"
    if lyft_map.read_bytes() != lyft_map_bytes(city):
        raise InputError(f"{lyft_map} is not the map this generator writes: regenerate the sample (make sample) "
                         "before the benchmark, so both share one map")
    start = time.perf_counter()
    write_lyft_splits(city, options.out / "lyft", ((TEST_SPLIT, options.lyft_scenes),))
    timings["lyft_s"] = time.perf_counter() - start
    start = time.perf_counter()
    write_nuplan(city, options.out / "nuplan", options.nuplan_logs, options.nuplan_scenes_per_log,
                 split=TEST_SPLIT, maps=False)
    timings["nuplan_s"] = time.perf_counter() - start
    return timings


def parse(argv: list[str] | None = None) -> tuple[BenchmarkOptions, bool]:
    defaults = BenchmarkOptions()
    p = argparse.ArgumentParser(prog="python -m pipelines.sample.benchmark", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lyft-scenes", type=int, default=defaults.lyft_scenes)
    p.add_argument("--nuplan-logs", type=int, default=defaults.nuplan_logs)
    p.add_argument("--nuplan-scenes-per-log", type=int, default=defaults.nuplan_scenes_per_log)
    p.add_argument("--seed", type=int, default=defaults.seed, help="the benchmark city's traffic seed")
    p.add_argument("--out", type=Path, default=defaults.out, help="the sample's root (lyft/ and nuplan/ under it)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    return BenchmarkOptions(args.lyft_scenes, args.nuplan_logs, args.nuplan_scenes_per_log, args.seed,
                            args.out), args.quiet


def main(argv: list[str] | None = None) -> int:
    try:
        options, quiet = parse(argv)
        timings = write_benchmark(options, progress=not quiet)
    except InputError as err:
        return print_error(err)
    print(f"benchmark splits written under {options.out} ({', '.join(f'{k} {v:.1f}' for k, v in timings.items())})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

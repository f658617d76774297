"""Generate the sample datasets: simulate the city once, then write it as Lyft and as nuPlan."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

from core.errors import InputError
from pipelines.sample.city import SimulatedCity
from pipelines.sample.lyft_writer import write_lyft
from pipelines.sample.nuplan_log_writer import write_nuplan
from pipelines.sample.simulate import CitySimulationConfig, simulate

LYFT_SCENE_S = 25.0
NUPLAN_SCENE_S = 20.0
HOSTS = 6


@dataclass(frozen=True)
class SampleOptions:
    seed: int = 0
    lyft_train_scenes: int = 40
    lyft_validate_scenes: int = 10
    nuplan_logs: int = 6
    nuplan_scenes_per_log: int = 5
    out: Path = Path("data/sample")

    def validate(self) -> None:
        """Reject options that cannot give a sample, with one line naming the option."""
        if self.seed < 0:
            raise InputError(f"--seed must be >= 0, got {self.seed}")
        for name in ("lyft_train_scenes", "nuplan_logs", "nuplan_scenes_per_log"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.lyft_validate_scenes < 0:
            raise InputError(f"--lyft-validate-scenes must be >= 0, got {self.lyft_validate_scenes}")
        total = self.lyft_train_scenes + self.lyft_validate_scenes
        if total > 1000 or self.nuplan_logs * self.nuplan_scenes_per_log > 1000:
            raise InputError("a sample is meant to be small: at most 1000 Lyft scenes and 1000 nuPlan scenes")
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"--out {self.out} exists and is not a directory")

    def simulation(self) -> CitySimulationConfig:
        """Simulate just long enough for every host to drive its share of scenes and logs."""
        lyft = math.ceil((self.lyft_train_scenes + self.lyft_validate_scenes) / HOSTS) * LYFT_SCENE_S
        nuplan = math.ceil(self.nuplan_logs / HOSTS) * self.nuplan_scenes_per_log * NUPLAN_SCENE_S
        return CitySimulationConfig(seed=self.seed, duration_s=max(lyft, nuplan) + 1.0, hosts=HOSTS)


def generate(options: SampleOptions, progress: bool = True) -> dict[str, float]:
    """Write ``<out>/lyft`` and ``<out>/nuplan``; returns the seconds each stage took."""
    options.validate()
    timings = {}
    start = time.perf_counter()
    city = simulate(options.simulation(), progress=progress)
    timings["simulate_s"] = time.perf_counter() - start
    timings.update(write_sample(city, options))
    return timings


def write_sample(city: SimulatedCity, options: SampleOptions) -> dict[str, float]:
    """Both writers over one simulated city; returns the seconds each took."""
    timings = {}
    start = time.perf_counter()
    write_lyft(city, options.out / "lyft", options.lyft_train_scenes, options.lyft_validate_scenes)
    timings["lyft_s"] = time.perf_counter() - start
    start = time.perf_counter()
    write_nuplan(city, options.out / "nuplan", options.nuplan_logs, options.nuplan_scenes_per_log)
    timings["nuplan_s"] = time.perf_counter() - start
    return timings

"""``python -m pipelines.tools.mpc_bench``: the MPC's batched solver against scipy SLSQP on 384 random feasible
references, as one JSON line (also part of ``make bench``)."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict

import torch
from torch import Tensor

from core.contract import STATE_DIM
from modules.mpc import CONTROL_DIM, MPCConfig, MPCSmoother, cost, rollout


def random_references(
    num: int, steps: int, config: MPCConfig, generator: torch.Generator | None = None, noise: float = 0.1
) -> tuple[Tensor, Tensor]:
    """Feasible references: roll the dynamics out from random urban initial states under smooth random
    in-bound controls, then add position/yaw noise of the size a network output carries.
    Returns (reference, x0)."""
    g = generator

    def uniform(low: float, high: float, *shape: int) -> Tensor:
        return low + (high - low) * torch.rand(*shape, generator=g, dtype=torch.float64)

    x0 = torch.zeros(num, STATE_DIM, dtype=torch.float64)
    x0[:, 2] = uniform(-0.3, 0.3, num)
    x0[:, 3] = uniform(0.0, 15.0, num)
    x0[:, 5] = uniform(-0.2, 0.2, num)
    x0[:, 6] = uniform(-1.5, 1.5, num)
    lower, upper = (
        torch.tensor(config.u_min, dtype=torch.float64),
        torch.tensor(config.u_max, dtype=torch.float64),
    )
    drift = torch.cumsum(0.3 * torch.randn(num, steps, CONTROL_DIM, generator=g, dtype=torch.float64), dim=1)
    controls = (0.3 * (lower + upper) + 0.25 * (upper - lower) * torch.tanh(drift)).clamp(lower, upper)
    states = rollout(controls, x0, config.dt)
    reference = states[..., :3] + noise * torch.randn(
        num, steps, 3, generator=g, dtype=torch.float64
    ) * torch.tensor([1.0, 1.0, 0.2], dtype=torch.float64)
    return reference, x0


def run_benchmark(
    batch: int = 64, samples: int = 6, steps: int = 15, seed: int = 0, repeats: int = 3
) -> dict:
    """Smooth the same batch x samples references with both solvers; time them and compare the costs.

    Both run on one CPU thread (SLSQP is sequential anyway), so the speedup is the algorithm's, not extra
    cores'; the batched time is the best of `repeats` runs after a warm-up."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        smoother = MPCSmoother()
        generator = torch.Generator().manual_seed(seed)
        reference64, x064 = random_references(batch * samples, steps, smoother.config, generator)
        reference, x0 = reference64.float(), x064.float()
        smoother.solve(reference, x0, "batched")  # warm-up
        batched_times = []
        for _ in range(repeats):
            start = time.perf_counter()
            batched = smoother.solve(reference, x0, "batched")
            batched_times.append(time.perf_counter() - start)
        start = time.perf_counter()
        slsqp = smoother.solve(reference64, x064, "slsqp")
        slsqp_seconds = time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
    ratio = cost(batched.double(), reference64, x064, smoother.config) / cost(
        slsqp, reference64, x064, smoother.config
    )
    batched_seconds = min(batched_times)
    return {
        "trajectories": batch * samples,
        "batched_seconds": round(batched_seconds, 4),
        "slsqp_seconds": round(slsqp_seconds, 3),
        "speedup": round(slsqp_seconds / batched_seconds, 1),
        "cost_ratio_median": round(ratio.median().item(), 6),
        "cost_ratio_max": round(ratio.max().item(), 6),
        "device": "cpu",
        "threads": 1,
        "batched_dtype": "float32",
        "config": asdict(smoother.config),
    }


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.mpc_bench", description=__doc__)
    parser.add_argument("--seed", type=int, default=0, help="seed of the random references")
    args = parser.parse_args()
    print(json.dumps(run_benchmark(seed=args.seed)))


if __name__ == "__main__":
    main()

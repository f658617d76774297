"""``make bench``: run every benchmark of the project, print each result and write them as JSON."""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

OUT = Path("outputs/bench")


def bench_sample() -> dict:
    """Seconds to simulate and write the default sample, and its size on disk."""
    from pipelines.sample.generate import SampleOptions, generate

    root = Path(tempfile.mkdtemp(prefix="bench-sample-"))
    try:
        start = time.perf_counter()
        timings = generate(SampleOptions(out=root), progress=False)
        total = time.perf_counter() - start
        sizes = {name: sum(p.stat().st_size for p in (root / name).rglob("*") if p.is_file())
                 for name in ("lyft", "nuplan")}
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {"total_s": total, **timings, **{f"{k}_bytes": v for k, v in sizes.items()}}


def bench_mpc() -> dict:
    from modules.mpc import run_benchmark

    return run_benchmark()


BENCHMARKS: dict[str, Callable[[], dict]] = {"sample": bench_sample, "mpc": bench_mpc}


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    for name, bench in BENCHMARKS.items():
        result = bench()
        line = json.dumps({"benchmark": name, **result})
        print(line, flush=True)
        (OUT / f"{name}.json").write_text(line + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

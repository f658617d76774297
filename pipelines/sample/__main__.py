"""``python -m pipelines.sample``: write the Lyft and nuPlan sample datasets (see ``--help``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from core.errors import InputError, print_error
from pipelines.sample.generate import SampleOptions, generate


def parse(argv: list[str] | None = None) -> tuple[SampleOptions, bool]:
    """Options and whether to stay quiet."""
    defaults = SampleOptions()
    p = argparse.ArgumentParser(prog="python -m pipelines.sample", description=__doc__)
    p.add_argument("--seed", type=int, default=defaults.seed, help="simulation seed (same seed, same bytes)")
    p.add_argument("--lyft-train-scenes", type=int, default=defaults.lyft_train_scenes)
    p.add_argument("--lyft-validate-scenes", type=int, default=defaults.lyft_validate_scenes)
    p.add_argument("--nuplan-logs", type=int, default=defaults.nuplan_logs)
    p.add_argument("--nuplan-scenes-per-log", type=int, default=defaults.nuplan_scenes_per_log,
                   help="the devkit's scenario query needs at least 5")
    p.add_argument("--out", type=Path, default=defaults.out, help="output root (lyft/ and nuplan/ go under it)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    opts = SampleOptions(args.seed, args.lyft_train_scenes, args.lyft_validate_scenes, args.nuplan_logs,
                         args.nuplan_scenes_per_log, args.out)
    return opts, args.quiet


def main(argv: list[str] | None = None) -> int:
    try:
        opts, quiet = parse(argv)
        timings = generate(opts, progress=not quiet)
    except InputError as err:
        print_error(err)
        return 2  # a usage error, as argparse's own
    print(f"sample written to {opts.out} ({', '.join(f'{k} {v:.1f}' for k, v in timings.items())})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python -m pipelines.tables [RUNS_DIR] [--table 1|2] [--out DIR]``: print Table 1 (default: the runs of
``make table1`` in outputs/table1) or Table 2 (``--table 2``: an ablation sweep's folder) from the closed-loop
reports under RUNS_DIR, and write ``table<N>.md``, ``table<N>.tex`` and ``table<N>.png`` to ``--out`` (default:
RUNS_DIR)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipelines.tables.write import write_table

DEFAULT_RUNS = Path("outputs/table1")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tables", description=__doc__)
    parser.add_argument("runs_dir", type=Path, nargs="?", default=DEFAULT_RUNS,
                        help="folder holding the evaluated training runs (searched recursively)")
    parser.add_argument("--table", type=int, choices=(1, 2), default=1, help="1: the baselines, 2: the ablations")
    parser.add_argument("--out", type=Path, default=None, help="write the .md, .tex and .png here")
    args = parser.parse_args(argv)
    if not args.runs_dir.is_dir():
        print(f"error: {args.runs_dir} is not a directory", file=sys.stderr)
        return 2
    write_table(args.table, args.runs_dir, args.out or args.runs_dir)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

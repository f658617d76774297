"""``python -m pipelines.tables [RUNS_DIR] [--table 1|2] [--out DIR]``: print Table 1 (default: the runs of
``make table1`` in outputs/table1) or Table 2 (``--table 2``: an ablation sweep's folder) from the closed-loop
reports under RUNS_DIR, and write ``table<N>.md``, ``table<N>.tex`` and ``table<N>.png`` to ``--out`` (default:
RUNS_DIR)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipelines.atomic import write_text_atomic
from pipelines.tables import table1, table2
from pipelines.tables.cells import METRICS
from pipelines.tables.figure import plot_rows

DEFAULT_RUNS = Path("outputs/table1")


def write_table(number: int, runs_dir: Path, out: Path) -> list[dict]:
    """Table ``number`` of the runs under ``runs_dir``, printed and written to ``out``; returns its rows."""
    module = table1 if number == 1 else table2
    rows = module.summarise(runs_dir)
    md = module.markdown(rows)
    print(md, end="")
    missing = [f"{r['label']} ({r['dataset']})" if "dataset" in r else r["label"] for r in rows if r["runs"] == 0]
    if missing:
        print(f"rows without finished runs: {', '.join(missing)}")
    write_text_atomic(out / f"table{number}.md", md)  # creates the folder if it does not exist yet
    write_text_atomic(out / f"table{number}.tex", module.latex(rows))
    labelled = [{**r, "label": f"{r['label']} ({r['dataset']})"} if "dataset" in r else r for r in rows]
    plot_rows(labelled, METRICS, out / f"table{number}.png")
    return rows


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

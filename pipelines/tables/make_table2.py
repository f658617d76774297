"""``make ablations`` (``python -m pipelines.tables.make_table2``): train and evaluate Table 2's rows (the
``conf/experiment/ablation/`` configs, Lyft as in the paper) for seeds 0, 1, 2 at this machine's size
(``size=sample_cpu``), then print Table 2 (``pipelines.tables.table2``).

Each run is a train.py process into ``<out>/<row>/seed<k>/`` and an evaluate.py process into its ``closed_loop/``
(the first ``--num-scenes`` scenes of the evaluation split, renders off), each logged beside its output. The runs
go seed by seed (every row's seed 0 first), so a sweep stopped part-way has every row for its first seeds and
paired comparisons on the same scenes are possible early. A rerun resumes as ``make_table1`` does: finished
evaluations are kept, finished trainings are not repeated, an interrupted one resumes from its checkpoint; a
failed run does not stop the others, and the command then exits 1 naming them. ``--jobs N`` runs N at a time.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pipelines.run_config import RUN_CONFIG, read_run_config
from pipelines.tables import table2
from pipelines.tables.runs import (
    add_run_arguments,
    finish,
    for_each_run,
    parse_run_arguments,
    run_logged,
    train_and_evaluate,
)

ROWS = tuple(key for key, *_ in table2.ROWS)


def train_command(row: str, seed: int, run_dir: Path, size: str, extra: Sequence[str]) -> list[str]:
    sized = ["size=sample_cpu"] if size == "sample_cpu" else []
    return [sys.executable, "train.py", f"experiment=ablation/{row}", *sized, f"seed={seed}",
            f"hydra.run.dir={run_dir}", *extra]


def evaluate_command(run_dir: Path, num_scenes: int | None, extra: Sequence[str]) -> list[str]:
    """evaluate.py on the run's last checkpoint, on the dataset it trained on, into ``closed_loop/``."""
    dataset = read_run_config(run_dir / RUN_CONFIG).dataset.name
    scenes = "null" if num_scenes is None else str(num_scenes)
    return [sys.executable, "evaluate.py", f"ckpt={run_dir / 'checkpoints' / 'last.ckpt'}", f"dataset={dataset}",
            f"num_scenes={scenes}", f"hydra.run.dir={run_dir / 'closed_loop'}", "render.figures=0",
            "render.animations=0", *extra]


def run_all(rows: Sequence[str], seeds: Sequence[int], out: Path, size: str, num_scenes: int | None,
            train_args: Sequence[str], eval_args: Sequence[str], jobs: int = 1) -> list[str]:
    """Train and evaluate every (seed, row) not finished yet, seed by seed (``jobs`` at a time); returns what
    failed."""
    def run(todo: tuple[str, int, Path]) -> list[str]:
        row, seed, run_dir = todo
        name = f"{row} (seed {seed})"

        def evaluate() -> str | None:
            if (run_dir / "closed_loop" / "report.json").is_file():
                return None
            log = run_dir / "closed_loop.log"
            status = run_logged(evaluate_command(run_dir, num_scenes, eval_args), log)
            return None if status == 0 else f"{name}: evaluate.py exited {status}, see {log}"

        return train_and_evaluate(run_dir, name, train_command(row, seed, run_dir, size, train_args), evaluate)

    todo = [(row, seed, out / row / f"seed{seed}") for seed in seeds for row in rows]
    return for_each_run(todo, run, lambda t: f"{t[0]} seed {t[1]}", "table2", jobs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tables.make_table2", description=__doc__)
    add_run_arguments(parser, Path("outputs/table2"))
    parser.add_argument("--rows", nargs="+", default=None, help="only these rows (e.g. std_2 wo_mpc); default: all")
    args = parse_run_arguments(parser, argv)
    unknown = sorted(set(args.rows or ()) - set(ROWS))
    if unknown:
        print(f"error: --rows: no Table 2 row {', '.join(unknown)} (rows: {', '.join(ROWS)})", file=sys.stderr)
        return 2
    rows = [row for row in ROWS if args.rows is None or row in args.rows]
    failed = run_all(rows, args.seeds, args.out, args.size, args.num_scenes or None, args.train_arg, args.eval_arg,
                     args.jobs)
    return finish(2, args.out, failed)


if __name__ == "__main__":
    raise SystemExit(main())

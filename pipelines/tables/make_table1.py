"""``make table1`` (``python -m pipelines.tables.make_table1``): train and evaluate every Table 1 row the platform
has, on the dataset the paper reports it for, for seeds 0, 1, 2 at this machine's size (``size=sample_cpu``),
and evaluate the rule-based planners (``table1.PLANNERS``, nuPlan) once on the same scenes, then print Table 1
(``pipelines.tables.table1``).

Each run is a train.py process into ``<out>/<dataset>/<policy>/seed<k>/`` and an evaluate.py process into its
``closed_loop/`` (the scenes of the dataset's evaluation split, renders off); a nuPlan run (a planner's too) is
evaluated a second time with the devkit's CLS-R agents into ``closed_loop_r/`` for Table 1's CLS-R column
(not with ``--no-cls-r``). Each process logs to a file beside its output, so the console shows one progress bar (runs
done, rate, ETA) and one line per failure. A rerun resumes:
finished evaluations are kept, finished trainings are not repeated and an interrupted one resumes from its
checkpoint (train.py's auto-resume). A failed run does not stop the others; the command then exits 1 naming them.
``--jobs N`` runs N training runs at a time (the planners' evaluations follow, one at a time).
A cluster user runs the same rows at the paper's size with ``trainer=ddp_4gpu`` (``--size paper``: the rows' paper
configs; on SLURM, scripts/slurm/train_ddp_4gpu.sbatch takes a row's experiment as its first argument).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from pipelines.tables import table1
from pipelines.tables.runs import (
    add_run_arguments,
    fail,
    finish,
    for_each_run,
    parse_run_arguments,
    run_logged,
    train_and_evaluate,
)

# evaluate.py's agents for CLS-R: IDM along the lane graph (the report's key is then cls_r)
REACTIVE = ("simulation.reactive_agents=true", "simulation.reactive_model=lane_graph")


def train_command(row: table1.Row, seed: int, run_dir: Path, size: str, extra: Sequence[str]) -> list[str]:
    overrides = row.train_overrides if size == "sample_cpu" else [f"experiment={row.paper_experiment}"]
    return [sys.executable, "train.py", *overrides, f"dataset={row.dataset}", f"seed={seed}",
            f"hydra.run.dir={run_dir}", *extra]


def evaluation_dir(run_dir: Path, reactive: bool) -> Path:
    """Where the run's evaluation goes: ``closed_loop/``, or with CLS-R's agents ``closed_loop_r/``."""
    return run_dir / (table1.REACTIVE_DIR if reactive else "closed_loop")


def evaluate_command(row: table1.Row | table1.Planner, run_dir: Path, num_scenes: int | None,
                     extra: Sequence[str], reactive: bool = False) -> list[str]:
    """evaluate.py on the row's dataset into ``evaluation_dir``: a model row's checkpoint of ``run_dir``, a
    planner row's ``policy=``; ``reactive``: with CLS-R's agents (``REACTIVE``)."""
    scenes = "null" if num_scenes is None else str(num_scenes)
    ckpt = run_dir / "checkpoints" / "last.ckpt"
    what = f"policy={row.policy}" if isinstance(row, table1.Planner) else f"ckpt={ckpt}"
    return [sys.executable, "evaluate.py", what, f"dataset={row.dataset}", f"num_scenes={scenes}",
            f"hydra.run.dir={evaluation_dir(run_dir, reactive)}", "render.figures=0", "render.animations=0",
            *(REACTIVE if reactive else ()), *extra]


def evaluate(row: table1.Row | table1.Planner, run_dir: Path, num_scenes: int | None, extra: Sequence[str],
             name: str, cls_r: bool) -> str | None:
    """The run's evaluations not finished yet (its report.json absent): the normal one and, on nuPlan with
    ``cls_r``, the one with CLS-R's agents, logged beside their folders; what failed, or None. A failed first
    evaluation skips the second: the table shows no row without it."""
    for reactive in (False, True) if cls_r and row.dataset == "nuplan" else (False,):
        folder = evaluation_dir(run_dir, reactive)
        if (folder / "report.json").is_file():
            continue
        log = folder.with_name(f"{folder.name}.log")
        status = run_logged(evaluate_command(row, run_dir, num_scenes, extra, reactive), log)
        if status != 0:
            return f"{name}: evaluate.py exited {status}, see {log}"
    return None


def jobs_of(rows: Sequence[table1.Row], seeds: Sequence[int], out: Path) -> list[tuple[table1.Row, int, Path]]:
    return [(row, seed, out / row.dataset / row.policy / f"seed{seed}") for row in rows for seed in seeds]


def run_all(rows: Sequence[table1.Row], seeds: Sequence[int], out: Path, size: str, num_scenes: int | None,
            train_args: Sequence[str], eval_args: Sequence[str], cls_r: bool = True, jobs: int = 1) -> list[str]:
    """Train and evaluate every (row, seed) not finished yet (``evaluate``), ``jobs`` at a time; returns what
    failed."""
    def run(todo: tuple[table1.Row, int, Path]) -> list[str]:
        row, seed, run_dir = todo
        name = f"{row.label} ({row.dataset}, seed {seed})"
        return train_and_evaluate(run_dir, name, train_command(row, seed, run_dir, size, train_args),
                                  lambda: evaluate(row, run_dir, num_scenes, eval_args, name, cls_r))

    return for_each_run(jobs_of(rows, seeds, out), run, lambda t: f"{t[0].policy} {t[0].dataset} seed {t[1]}",
                        "table1", jobs)


def evaluate_planners(planners: Sequence[table1.Planner], out: Path, num_scenes: int | None,
                      eval_args: Sequence[str], cls_r: bool = True) -> list[str]:
    """Evaluate every planner not evaluated yet into ``<out>/<dataset>/<policy>/`` (``evaluate``); returns what
    failed."""
    failed: list[str] = []
    for planner in tqdm(planners, desc="table1 planners", unit="run", dynamic_ncols=True):
        run_dir = out / planner.dataset / planner.policy
        if message := evaluate(planner, run_dir, num_scenes, eval_args, f"{planner.label} ({planner.dataset})",
                               cls_r):
            fail(failed, message)
    return failed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tables.make_table1", description=__doc__)
    add_run_arguments(parser, Path("outputs/table1"))
    parser.add_argument("--rows", nargs="+", default=None,
                        help="only these policies (e.g. physvarmix bc_perturb idm); default: every row on the platform")
    parser.add_argument("--datasets", nargs="+", choices=table1.DATASETS, default=list(table1.DATASETS))
    parser.add_argument("--no-cls-r", dest="cls_r", action="store_false",
                        help="no second evaluation of the nuPlan runs with CLS-R's agents (quicker; CLS-R: --)")
    args = parse_run_arguments(parser, argv)
    known = {row.policy for row in table1.ROWS} | {p.policy for p in table1.PLANNERS}
    unknown = sorted(set(args.rows or ()) - known)
    if unknown:
        print(f"error: --rows: no Table 1 row {', '.join(unknown)} (rows: {', '.join(sorted(known))})",
              file=sys.stderr)
        return 2
    chosen = [row for row in table1.ROWS if row.dataset in args.datasets and (args.rows is None or
                                                                             row.policy in args.rows)]
    absent = [f"{row.label} ({row.dataset})" for row in chosen if not row.available]
    if absent:
        print(f"not on the platform yet (skipped): {', '.join(absent)}")
    planners = [p for p in table1.PLANNERS if p.available and p.dataset in args.datasets and (args.rows is None or
                                                                                           p.policy in args.rows)]
    failed = run_all([row for row in chosen if row.available], args.seeds, args.out, args.size,
                     args.num_scenes or None, args.train_arg, args.eval_arg, args.cls_r, args.jobs)
    failed += evaluate_planners(planners, args.out, args.num_scenes or None, args.eval_arg, args.cls_r)
    return finish(1, args.out, failed)


if __name__ == "__main__":
    raise SystemExit(main())

"""What the table drivers (``make_table1``, ``make_table2``) share: their common options (``add_run_arguments``,
``parse_run_arguments``), the runs done one after another or ``--jobs`` at a time under one progress bar
(``for_each_run``), a run's training finished (``trained``) or done once (``train_once``) before its evaluation
(``train_and_evaluate``), a command run from the project root with its output in a log (``run_logged``), a failure
printed above the progress bar and kept (``fail``), and the table written with the exit status (``finish``)."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TypeVar

from tqdm import tqdm

from core.errors import InputError
from modules.lightning_module import read_checkpoint
from pipelines.run_config import RUN_CONFIG, read_run_config, run_max_steps
from pipelines.tables.write import write_table

ROOT = Path(__file__).resolve().parents[2]
SIZES = ("sample_cpu", "paper")
Run = TypeVar("Run")


def add_run_arguments(parser: argparse.ArgumentParser, default_out: Path) -> None:
    """The options every table driver takes: where the runs go, which seeds and size, how many scenes, and the
    extra train.py / evaluate.py overrides."""
    parser.add_argument("--out", type=Path, default=default_out, help="the runs' root folder")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--size", choices=SIZES, default="sample_cpu", help="sample_cpu (this machine) or paper")
    parser.add_argument("--num-scenes", type=int, default=10, help="closed-loop scenes per evaluation (0: all)")
    parser.add_argument("--train-arg", action="append", default=[], help="an extra train.py override (repeatable)")
    parser.add_argument("--eval-arg", action="append", default=[], help="an extra evaluate.py override (repeatable)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="runs at a time, each in its own processes with its share of the cores (default 1)")


def parse_run_arguments(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """The parsed options with ``--out`` made absolute: the reports record their training run by this path, so
    it stays valid from any folder."""
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    args.out = args.out.resolve()
    return args


def for_each_run(todo: Sequence[Run], work: Callable[[Run], list[str]], label: Callable[[Run], str], desc: str,
                 jobs: int = 1) -> list[str]:
    """``work(run)`` (the run's failures) for every run under one progress bar; the failures in ``todo``'s order.
    With ``jobs`` > 1 that many runs go at once (threads that wait on the runs' processes), started in ``todo``'s
    order, and each process gets ``jobs``' share of the cores (``OMP_NUM_THREADS``, unless set already): the runs
    are independent and seeded, so their results are those of one at a time."""
    if jobs == 1:
        failures = []
        with tqdm(todo, desc=desc, unit="run", dynamic_ncols=True) as bar:
            for run in bar:
                bar.set_postfix_str(label(run))
                failures.append(work(run))
        return [message for messages in failures for message in messages]
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // jobs)))
    with ThreadPoolExecutor(jobs) as pool, tqdm(total=len(todo), desc=desc, unit="run", dynamic_ncols=True) as bar:
        futures = [pool.submit(work, run) for run in todo]
        for future in futures:
            future.add_done_callback(lambda _: bar.update())
        return [message for future in futures for message in future.result()]


def trained(run_dir: Path) -> bool:
    """Whether the run's last checkpoint reached its configured max_steps."""
    ckpt, config = run_dir / "checkpoints" / "last.ckpt", run_dir / RUN_CONFIG
    if not (ckpt.is_file() and config.is_file()):
        return False
    try:
        return read_checkpoint(ckpt)["global_step"] >= run_max_steps(read_run_config(config), config)
    except InputError:  # a truncated checkpoint: train.py says what to do with it
        return False


def train_once(command: list[str], run_dir: Path, name: str, failed: list[str]) -> bool:
    """Whether the run in ``run_dir`` is trained, running ``command`` (logged to its ``train.log``) if it is not
    yet; a training that fails or stops short is added to ``failed``."""
    if trained(run_dir):
        return True
    status = run_logged(command, run_dir / "train.log")
    if status != 0 or not trained(run_dir):
        fail(failed, f"{name}: train.py exited {status}, see {run_dir / 'train.log'}")
        return False
    return True


def train_and_evaluate(run_dir: Path, name: str, train_command: list[str],
                       evaluate: Callable[[], str | None]) -> list[str]:
    """One table run's failures: its training (``train_once``) unless its evaluation is already written, then
    ``evaluate()`` (what failed, or None; it skips the evaluations already written)."""
    failed: list[str] = []
    if not (run_dir / "closed_loop" / "report.json").is_file() and not train_once(train_command, run_dir, name,
                                                                                  failed):
        return failed
    if message := evaluate():
        fail(failed, message)
    return failed


def run_logged(command: list[str], log: Path) -> int:
    """The command from the project root, its output to ``log``; its exit status."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as out:
        out.write(f"$ {' '.join(command)}\n")
        out.flush()
        return subprocess.run(command, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT).returncode


def fail(failed: list[str], message: str) -> None:
    """Add ``message`` to the failures and print it above the progress bar."""
    failed.append(message)
    tqdm.write(f"error: {message}", file=sys.stderr)


def finish(number: int, out: Path, failed: list[str]) -> int:
    """Table ``number`` of the runs under ``out``, printed and written there; 1 naming the failed runs, else 0."""
    write_table(number, out, out)
    if failed:
        print(f"error: {len(failed)} run(s) failed: " + "; ".join(failed), file=sys.stderr)
        return 1
    return 0

"""What the table drivers (``make_table1``, ``make_table2``) share: a run's training is finished (``trained``), a
command runs from the project root with its output in a log (``run_logged``), a failure is printed above the
progress bar and kept (``fail``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tqdm import tqdm

from core.errors import InputError
from modules.lightning_module import read_checkpoint
from pipelines.run_config import RUN_CONFIG, read_run_config, run_max_steps

ROOT = Path(__file__).resolve().parents[2]
SIZES = ("sample_cpu", "paper")


def trained(run_dir: Path) -> bool:
    """Whether the run's last checkpoint reached its configured max_steps."""
    ckpt, config = run_dir / "checkpoints" / "last.ckpt", run_dir / RUN_CONFIG
    if not (ckpt.is_file() and config.is_file()):
        return False
    try:
        return read_checkpoint(ckpt)["global_step"] >= run_max_steps(read_run_config(config), config)
    except InputError:  # a truncated checkpoint: train.py says what to do with it
        return False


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

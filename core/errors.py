"""The one error type for expected failures, and the one handler every entry point wraps its work in.

An expected failure is one a user causes and can fix (a missing or corrupt file, a bad config value): it is
raised as ``InputError`` with a message that names the problem and the file or setting, and the entry point
prints it as a single ``error: ...`` line, last, and exits 1. Anything else is a bug and keeps its traceback.
``InputError`` derives from ``ValueError`` so code that already catches ``ValueError`` keeps working.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager


class InputError(ValueError):
    """A failure caused by the input (files, config values), reported as one line."""


def _is_first_rank() -> bool:
    """True in a single process and in rank 0 of a distributed launch (torchrun, SLURM, Lightning's spawn), so
    a failure every rank meets is printed once."""
    for var in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        if os.environ.get(var) not in (None, "", "0"):
            return False
    return True


def _close_wandb() -> None:
    """Finish an open wandb run first, so its console lines come before the error line, not after it."""
    wandb = sys.modules.get("wandb")
    if wandb is not None and getattr(wandb, "run", None) is not None:
        wandb.finish(exit_code=1)  # wandb 0.31's finish takes no quiet argument


def print_error(err: InputError) -> int:
    """Print ``error: <message>`` on one line, last (rank 0 only); returns the exit status 1. For entry points
    that return a status (argparse mains); Hydra mains use ``one_line_errors``."""
    _close_wandb()
    if _is_first_rank():
        message = " ".join(str(err).split())  # one line, whatever the message holds
        print(f"error: {message}", file=sys.stderr, flush=True)
    return 1


@contextmanager
def one_line_errors() -> Iterator[None]:
    """``with one_line_errors(): work()``: an ``InputError`` becomes ``error: <message>`` on stderr (rank 0
    only) and exit status 1."""
    try:
        yield
    except InputError as err:
        sys.exit(print_error(err))

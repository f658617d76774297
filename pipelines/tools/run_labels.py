"""``RUN[=LABEL]`` command-line arguments of the tools that compare run folders (curves, drift)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


def labelled_runs(specs: Iterable[str]) -> dict[str, Path]:
    """{label: folder} from ``PATH`` or ``PATH=LABEL`` (no label: the folder's name)."""
    runs = {}
    for spec in specs:
        path, _, label = spec.partition("=")
        runs[label or Path(path).name] = Path(path)
    return runs

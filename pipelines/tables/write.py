"""Writing a paper table: printed, and saved as ``table<N>.md``, ``table<N>.tex`` and ``table<N>.png``."""

from __future__ import annotations

from pathlib import Path

from core.atomic import write_text_atomic
from pipelines.tables import table1, table2
from pipelines.tables.cells import METRICS
from pipelines.tables.figure import plot_rows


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

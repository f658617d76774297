"""Shared by the nuPlan tests: plain sqlite3 reads of a release file and changed copies of one (the expectations
are recomputed from the source without our readers)."""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
from pathlib import Path


def query(db: Path, sql: str, params: tuple = ()) -> list[tuple]:
    with contextlib.closing(sqlite3.connect(db)) as conn:
        return conn.execute(sql, params).fetchall()


def changed_copy(src: Path, dst_dir: Path, *statements: str) -> Path:
    """A copy of ``src`` under ``dst_dir`` with ``statements`` applied."""
    dst = dst_dir / src.name
    shutil.copyfile(src, dst)
    with contextlib.closing(sqlite3.connect(dst)) as conn:
        for sql in statements:
            conn.execute(sql)
        conn.commit()
    return dst

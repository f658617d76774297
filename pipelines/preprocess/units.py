"""Units of preprocessing work, their results, and the fingerprints that make reruns resume.

A *unit* is the smallest piece converted on its own: a chunk-aligned block of Lyft scenes, one nuPlan
log, or one map. Every unit writes its own part files, so the output does not depend on how units are
spread over workers or machines.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

MAP_SPLIT = "maps"


@dataclass(frozen=True)
class Unit:
    key: str  # unique within the dataset; names the part files
    split: str  # a data split, or MAP_SPLIT
    source: str  # the file or store it reads
    fingerprint: str  # cheap identity of the source (sizes, mtimes): a changed source is redone
    params: tuple = ()


@dataclass
class UnitResult:
    key: str
    split: str
    rows: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (input id, one-line reason)
    fingerprint: str = ""  # the unit's source fingerprint and config hash when it was converted

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True, indent=1)

    @classmethod
    def from_json(cls, text: str) -> UnitResult:
        data = json.loads(text)
        data["skipped"] = [tuple(x) for x in data["skipped"]]
        return cls(**data)


def quick_fingerprint(path: Path) -> str:
    """Sizes and modification times of a file or of every file under a directory (a zarr store)."""
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    digest = hashlib.sha256()
    for p in files:
        st = p.stat()
        digest.update(f"{p.relative_to(path) if path.is_dir() else p.name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return digest.hexdigest()[:32]


def content_hash(path: Path) -> dict:
    """Size and sha256 of a file, or of a directory's files in path order (names included)."""
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    digest, size = hashlib.sha256(), 0
    for p in files:
        if path.is_dir():
            digest.update(str(p.relative_to(path)).encode() + b"\0")
        with p.open("rb") as fh:
            while chunk := fh.read(1 << 22):
                digest.update(chunk)
        size += p.stat().st_size
    return {"path": str(path), "size": size, "sha256": digest.hexdigest()}

"""What the driver records of a converted unit (``pipelines.datasets.adapter.Unit``): its result, written as
the unit's completion record so that reruns resume, and the content hashes of the sources in the manifests."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass
class UnitResult:
    key: str
    split: str
    rows: dict[str, int] = field(default_factory=dict)
    frames: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (input id, one-line reason)
    fingerprint: str = ""  # the unit's source fingerprint and config hash when it was converted
    digests: dict[str, dict] = field(default_factory=dict)  # table -> the part's {"size", "sha256"} as written

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True, indent=1)

    @classmethod
    def from_json(cls, text: str) -> UnitResult:
        data = json.loads(text)
        data["skipped"] = [tuple(x) for x in data["skipped"]]
        return cls(**data)


def part_digest(path: Path) -> dict:
    """Size and sha256 of a written part file: the manifest records them, readers and reruns check them."""
    data = Path(path).read_bytes()
    return {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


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

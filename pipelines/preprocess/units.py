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
    integrity: dict = field(default_factory=dict)  # a map unit's ``map_integrity`` ({} : not a map, or not checked)
    warnings: list[str] = field(default_factory=list)  # one line each, said when the unit converts (stored data kept)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True, indent=1)

    @classmethod
    def from_json(cls, text: str) -> UnitResult:
        data = json.loads(text)
        data["skipped"] = [tuple(x) for x in data["skipped"]]
        return cls(**data)


def missing_route_warning(source: str, records: list) -> list[str]:
    """One line for a unit whose scenes have no route where the dataset has routes (a nuPlan scene's
    ``roadblock_ids`` NULL or empty): they are stored with an empty route. None for Lyft (no routes at all)."""
    missing = [r.scene_id for r in records if r.route_roadblocks is not None and not r.route_roadblocks]
    if not missing:
        return []
    return [f"{source}: {len(missing)} of {len(records)} scenes have no route (scene.roadblock_ids NULL or empty; "
            f"first {missing[0]}): stored with an empty route"]


# Under on_error=raise a map fails when more than this fraction of its references dangle: the real Lyft map is
# expected to hold none (l5kit looks up every lane's traffic controls by id and would raise KeyError), so 1 % leaves
# room for a few stale ids of a release, while on the sample every cut losing 8 or more of its 228 elements dangles
# 1.7 % or more (docs/failure-modes.md).
MAX_DANGLING_FRACTION = 0.01


def map_integrity(source: str, references: dict[str, dict[str, int]]) -> dict:
    """A converted map's references to its own elements (a reader's ``meta["references"]``, per kind), totalled,
    with a one-line warning when some name no element of the map: a file cut between elements still parses."""
    total = sum(r["references"] for r in references.values())
    dangling = sum(r["dangling"] for r in references.values())
    warning = None
    if not total:
        warning = f"{source}: no element names another (0 references); is the map empty or cut?"
    elif dangling:
        kinds = ", ".join(f"{kind} {r['dangling']} of {r['references']}" for kind, r in references.items()
                          if r["dangling"])
        warning = (f"{source}: {dangling} of {total} references ({dangling / total:.1%}) name no element of the map "
                   f"({kinds}); is it truncated or cut?")
    return {"source": source, "references": total, "dangling": dangling, "by_kind": references, "warning": warning}


def too_dangling(integrity: dict) -> bool:
    """Whether more than ``MAX_DANGLING_FRACTION`` of a map's references dangle (fails under on_error=raise); a map
    without any counts as cut too: an empty file parses as a map without elements."""
    return integrity["dangling"] > MAX_DANGLING_FRACTION * integrity["references"] or not integrity["references"]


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

"""The lane graph: which lane follows, precedes, or lies left or right of which (LaneGCN's four relations).

Three stages, one representation each:

- a map's links by lane id (``attach_links``: what the readers produce, on the ``MapRecord``; links to lanes that
  are not in the map are dropped and counted in ``meta["dropped_links"]``, never invented),
- edges (``RELATIONS`` index, lane row, linked lane row) over a map's lanes (``link_edges``, from the shards) and
  over a scene's nearby lanes (``scene_links``),
- per sample frame, boolean adjacency matrices over the selected lanes in the ``lanes`` feature's order
  (``lane_adjacency``): ``lane_successor[a, b]`` is True when selected lane b is a successor of selected lane a
  (likewise predecessor, left, right). docs/shards.md.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping

import numpy as np

from core.scene import MapRecord

log = logging.getLogger(__name__)

RELATIONS = ("successor", "predecessor", "left", "right")
ADJACENCY_KEYS = tuple(f"lane_{relation}" for relation in RELATIONS)  # the feature names of the matrices


def attach_links(record: MapRecord, successors: Mapping[str, Iterable[str]], left: Mapping[str, str | None],
                 right: Mapping[str, str | None],
                 predecessors: Mapping[str, Iterable[str]] | None = None) -> MapRecord:
    """Set the record's lane links from links by lane id, keeping only links between lanes of the record.
    ``predecessors`` None (Lyft, whose map stores only ``lanes_ahead``) inverts the kept successors. Returns the
    record, its ``meta["dropped_links"]`` counting the dropped links per relation."""
    ids = [str(i) for i in record.lane_id.tolist()]
    known = set(ids)
    dropped = dict.fromkeys(RELATIONS, 0)

    def keep(relation: str, targets: Iterable[str]) -> tuple[str, ...]:
        targets = tuple(dict.fromkeys(str(t) for t in targets))  # the source's order, each once
        kept = tuple(t for t in targets if t in known)
        dropped[relation] += len(targets) - len(kept)
        return kept

    def one(relation: str, target: str | None) -> str | None:
        kept = keep(relation, [target] if target else [])
        return kept[0] if kept else None

    succ = [keep("successor", successors.get(i, ())) for i in ids]
    if predecessors is None:
        inverse: dict[str, list[str]] = {}
        for lane, targets in zip(ids, succ, strict=True):
            for target in targets:
                inverse.setdefault(target, []).append(lane)
        pred = [tuple(inverse.get(i, ())) for i in ids]
    else:
        pred = [keep("predecessor", predecessors.get(i, ())) for i in ids]
    record.lane_successors = _objects(succ)
    record.lane_predecessors = _objects(pred)
    record.lane_left_id = _objects([one("left", left.get(i)) for i in ids])
    record.lane_right_id = _objects([one("right", right.get(i)) for i in ids])
    record.meta["dropped_links"] = dropped
    if any(dropped.values()):
        log.info("map %s: dropped lane links to lanes not in the map: %s", record.map_id, dropped)
    return record


def _objects(values: list) -> np.ndarray:
    out = np.empty(len(values), object)
    out[:] = values
    return out


def record_links(record: MapRecord) -> tuple[list[list[str]], list[list[str]], list[str | None], list[str | None]]:
    """(successors, predecessors, left, right) per lane of the record, as lists (none where it holds no links)."""
    n = len(record.lane_id)
    if len(record.lane_successors) != n:
        return [[] for _ in range(n)], [[] for _ in range(n)], [None] * n, [None] * n
    return ([list(s) for s in record.lane_successors], [list(p) for p in record.lane_predecessors],
            list(record.lane_left_id), list(record.lane_right_id))


def link_edges(lane_index: Mapping[str, int], successors: list, predecessors: list, left: list,
               right: list) -> np.ndarray:
    """(E, 3) int32 edges (relation, lane row, linked lane row) from per-lane link ids (rows in ``lane_index``
    order); an id not in ``lane_index`` is skipped."""
    rows = []
    for relation, per_lane in enumerate((successors, predecessors, left, right)):
        for src, targets in enumerate(per_lane):
            if targets is None:
                continue
            for target in [targets] if isinstance(targets, str) else targets:
                dst = lane_index.get(target)
                if dst is not None:
                    rows.append((relation, src, dst))
    return np.array(rows, np.int32).reshape(-1, 3)


def scene_links(map_links: np.ndarray, lane_rows: np.ndarray, num_map_lanes: int) -> np.ndarray:
    """The map's edges between the lanes kept for a scene (``lane_rows``, map rows in the scene's order),
    renumbered to the scene's rows."""
    position = np.full(num_map_lanes, -1, np.int64)
    position[lane_rows] = np.arange(len(lane_rows))
    src, dst = position[map_links[:, 1]], position[map_links[:, 2]]
    keep = (src >= 0) & (dst >= 0)
    return np.column_stack([map_links[keep, 0], src[keep], dst[keep]]).astype(np.int32).reshape(-1, 3)


def lane_adjacency(links: np.ndarray, order: np.ndarray, ok: np.ndarray, num_lanes: int,
                   max_lanes: int) -> dict[str, np.ndarray]:
    """Per frame, the four adjacency matrices (n, max_lanes, max_lanes) bool over the selected lanes: ``order``
    (n, k) the scene rows of the slots, ``ok`` (n, k) the used slots, ``links`` the scene's edges over its
    ``num_lanes`` rows."""
    n, k = order.shape
    out = np.zeros((len(RELATIONS), n, max_lanes, max_lanes), bool)
    if len(links) and num_lanes:
        slot = np.full((n, num_lanes), -1, np.int64)
        frame, col = np.nonzero(ok)
        slot[frame, order[frame, col]] = col
        src, dst = slot[:, links[:, 1]], slot[:, links[:, 2]]  # (n, E)
        f, e = np.nonzero((src >= 0) & (dst >= 0))
        out[links[e, 0], f, src[f, e], dst[f, e]] = True
    return dict(zip(ADJACENCY_KEYS, out, strict=True))

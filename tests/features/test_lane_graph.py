"""The lane graph: read from both samples' source maps and checked against an independent read of them (the
protobuf messages, plain sqlite3 on the GeoPackage), through the shards; a hand-built three-lane map through the
shards to the feature builder's adjacency matrices."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from core.contract import InputSpec
from core.scene import MapRecord
from pipelines.datasets.lyft import map_pb
from pipelines.features import build_sample, build_step, index_scene
from pipelines.lane_graph import ADJACENCY_KEYS, RELATIONS, attach_links
from pipelines.preprocess.shard_reader import load_maps
from pipelines.preprocess.shards import map_tables, write_parquet

# ------------------------------------------------------------------------ both samples against their sources


def shard_links(shards: Path, dataset: str) -> dict[str, dict[str, dict[str, set[str]]]]:
    """map id -> relation -> lane id -> linked ids, read from maps/lanes with pyarrow alone."""
    table = pq.read_table(shards / dataset / "maps" / "lanes").to_pylist()
    out: dict = {}
    for row in table:
        links = out.setdefault(row["map_id"], {r: {} for r in RELATIONS})
        links["successor"][row["lane_id"]] = set(row["successor_ids"])
        links["predecessor"][row["lane_id"]] = set(row["predecessor_ids"])
        links["left"][row["lane_id"]] = {row["left_id"]} - {None}
        links["right"][row["lane_id"]] = {row["right_id"]} - {None}
    return out


def expected_lyft(pb: Path) -> dict[str, dict[str, set[str]]]:
    """The semantic map's own links: lanes_ahead, their inverse, adjacent_lane_change_left / right."""
    fragment = map_pb.MapFragment.FromString(pb.read_bytes())
    lanes = {e.id.id.decode(): e.element.lane for e in fragment.elements if e.element.WhichOneof("element") == "lane"}
    want = {r: {lane: set() for lane in lanes} for r in RELATIONS}
    for lane_id, lane in lanes.items():
        want["successor"][lane_id] = {a.id.decode() for a in lane.lanes_ahead}
        for ahead in want["successor"][lane_id]:
            want["predecessor"][ahead].add(lane_id)
        want["left"][lane_id] = {lane.adjacent_lane_change_left.id.decode()} - {""}
        want["right"][lane_id] = {lane.adjacent_lane_change_right.id.decode()} - {""}
    return want


def expected_nuplan(gpkg: Path) -> dict[str, dict[str, set[str]]]:
    """The GeoPackage's own links, by sqlite3: connectors' exit / entry lanes, lane groups' lane_index order."""
    with sqlite3.connect(gpkg) as db:
        lanes = db.execute("SELECT fid, lane_group_fid, lane_index FROM lanes_polygons").fetchall()
        connectors = db.execute("SELECT fid, exit_lane_fid, entry_lane_fid FROM lane_connectors").fetchall()
    ids = [f"lane_{f}" for f, _, _ in lanes] + [f"connector_{f}" for f, _, _ in connectors]
    want = {r: {i: set() for i in ids} for r in RELATIONS}
    for fid, exit_fid, entry_fid in connectors:
        want["successor"][f"lane_{exit_fid}"].add(f"connector_{fid}")
        want["predecessor"][f"connector_{fid}"].add(f"lane_{exit_fid}")
        want["successor"][f"connector_{fid}"].add(f"lane_{entry_fid}")
        want["predecessor"][f"lane_{entry_fid}"].add(f"connector_{fid}")
    slot = {(group, index): fid for fid, group, index in lanes}
    for fid, group, index in lanes:
        want["left"][f"lane_{fid}"] = {f"lane_{slot[(group, index - 1)]}"} if (group, index - 1) in slot else set()
        want["right"][f"lane_{fid}"] = {f"lane_{slot[(group, index + 1)]}"} if (group, index + 1) in slot else set()
    return want


def assert_same_graph(got: dict[str, dict[str, set[str]]], want: dict[str, dict[str, set[str]]]) -> None:
    for relation in RELATIONS:
        assert got[relation] == want[relation], relation  # every link present, none invented
    # the sample city is closed loops: every lane and connector continues and is entered
    assert all(got["successor"].values()) and all(got["predecessor"].values())


def test_lyft_lane_graph_round_trips_the_semantic_map(shards):
    (links,) = shard_links(shards, "lyft").values()
    want = expected_lyft(shards.parent / "sample" / "lyft" / "semantic_map" / "semantic_map.pb")
    assert_same_graph(links, want)
    assert sum(map(len, links["left"].values())) > 0 and sum(map(len, links["right"].values())) > 0


def test_nuplan_lane_graph_round_trips_the_geopackage(shards):
    maps = shard_links(shards, "nuplan")
    catalogue = json.loads((shards.parent / "sample" / "nuplan" / "maps" / "nuplan-maps-v1.0.json").read_text())
    assert maps
    for map_id, links in maps.items():
        gpkg = shards.parent / "sample" / "nuplan" / "maps" / map_id / catalogue[map_id]["version"] / "map.gpkg"
        assert_same_graph(links, expected_nuplan(gpkg))
        # lanes link to connectors only, and connectors to lanes (the devkit's alternating lane graph)
        for lane, targets in links["successor"].items():
            assert all(t.split("_")[0] != lane.split("_")[0] for t in targets), lane


def test_shard_edges_are_the_shard_links(shards):
    """load_maps' edges (relation, lane row, linked row) say what the lane table's id columns say."""
    for dataset in ("lyft", "nuplan"):
        maps = load_maps(shards / dataset, 20, 13)
        for map_id, links in shard_links(shards, dataset).items():
            ids = {row: lane for lane, row in maps[map_id].lane_index.items()}
            got = {r: {lane: set() for lane in links[r]} for r in RELATIONS}
            for relation, src, dst in maps[map_id].lane_links.tolist():
                got[RELATIONS[relation]][ids[src]].add(ids[dst])
            assert got == links


# ------------------------------------------------------------------------------------ a hand-built map

P = 20


def straight(x0: float, x1: float, y: float) -> np.ndarray:
    return np.column_stack([np.linspace(x0, x1, P), np.full(P, y)])


def three_lanes() -> MapRecord:
    """A (left, y = 1.75) and B (right, y = -1.75) side by side over x 0..20 m, C after A over 20..40 m; B's
    successor "ghost" is not in the map."""
    centres = np.stack([straight(0, 20, 1.75), straight(0, 20, -1.75), straight(20, 40, 1.75)])
    return MapRecord("m", np.array(["A", "B", "C"], object), centres, centres + [0, 1.75], centres - [0, 1.75],
                     np.zeros(3, bool), np.zeros(0, object), np.zeros((0, 13, 2)))


def test_three_lanes_neighbours_and_dropped_links():
    record = attach_links(three_lanes(), {"A": ["C"], "B": ["ghost"]}, {"B": "A", "C": "elsewhere"}, {"A": "B"})
    assert [tuple(s) for s in record.lane_successors] == [("C",), (), ()]
    assert [tuple(p) for p in record.lane_predecessors] == [(), (), ("A",)]  # the inverse of the kept successors
    assert record.lane_left_id.tolist() == [None, "A", None]
    assert record.lane_right_id.tolist() == ["B", None, None]
    assert record.meta["dropped_links"] == {"successor": 1, "predecessor": 0, "left": 1, "right": 0}
    explicit = attach_links(three_lanes(), {"A": ["C"]}, {}, {}, predecessors={"C": ["A", "ghost"], "A": []})
    assert [tuple(p) for p in explicit.lane_predecessors] == [(), (), ("A",)]
    assert explicit.meta["dropped_links"]["predecessor"] == 1


def scene_of(record: MapRecord, tmp_path: Path, frames: int = 40):
    """The record through the shards (maps/lanes and load_maps), and a scene whose ego drives along B from x=1."""
    for name, table in map_tables(record).items():
        write_parquet(table, tmp_path / "maps" / name / "part-map-m.parquet")
    (tmp_path / "maps" / "manifest.json").write_text(json.dumps({"parts": ["part-map-m.parquet"]}))
    m = load_maps(tmp_path, P, 13)["m"]
    t = np.arange(frames) * 0.1
    ego = np.column_stack([1.0 + 0.5 * t, np.full(frames, -1.75)])
    none = np.zeros(0)
    return index_scene(ego, np.zeros(frames), (t * 1e9).astype(np.int64), (40.0, -1.75), none.astype(np.int32),
                       none.astype(np.int64), np.zeros((0, 2)), none, np.zeros((0, 2)), none.astype(np.int8),
                       np.zeros((0, 2)), none.astype(np.int32), none.astype(np.int64), none.astype(np.int8),
                       m.lane_geometry, m.lane_has_light, m.crosswalks, 80.0, m.lane_links)


def expected_matrices(slots: list[str], max_lanes: int) -> dict[str, np.ndarray]:
    """The hand-made answer: A -> C successor, C -> A predecessor, A's right B, B's left A, over the slots."""
    links = {"successor": [("A", "C")], "predecessor": [("C", "A")], "left": [("B", "A")], "right": [("A", "B")]}
    out = {}
    for relation, key in zip(RELATIONS, ADJACENCY_KEYS, strict=True):
        matrix = np.zeros((max_lanes, max_lanes), bool)
        for a, b in links[relation]:
            if a in slots and b in slots:
                matrix[slots.index(a), slots.index(b)] = True
        out[key] = matrix
    return out


def slot_names(lanes: np.ndarray, mask: np.ndarray) -> list[str]:
    """Which lane each used slot of the ``lanes`` feature holds, by its centre line's y and x (ego frame)."""
    names = []
    for centre, used in zip(lanes[..., 0:2], mask, strict=True):
        if used:
            names.append("B" if centre[0, 1] < 1.0 else ("A" if centre[0, 0] < 10 else "C"))
    return names


@pytest.mark.parametrize("max_lanes", [30, 2])
def test_three_lanes_give_the_expected_adjacency(tmp_path, max_lanes):
    record = attach_links(three_lanes(), {"A": ["C"], "B": ["ghost"]}, {"B": "A"}, {"A": "B"})
    scene = scene_of(record, tmp_path)
    cfg = InputSpec(num_lanes=max_lanes, lane_points=P, causal_len=3, causal_interval=10, lane_graph=True)
    for out in (build_step(scene, 5, cfg), build_sample(scene, 25, cfg, 0.0, np.random.default_rng(0))):
        slots = slot_names(out["lanes"][-1], out["lanes_mask"][-1])
        assert slots == (["B", "A", "C"] if max_lanes == 30 else ["B", "A"])  # nearest first
        for key, matrix in expected_matrices(slots, max_lanes).items():
            assert out[key].dtype == bool and out[key].shape[-2:] == (max_lanes, max_lanes)
            np.testing.assert_array_equal(out[key][-1], matrix, err_msg=key)


def test_padded_frames_hold_no_links_and_the_switch_is_off_by_default(tmp_path):
    record = attach_links(three_lanes(), {"A": ["C"]}, {"B": "A"}, {"A": "B"})
    scene = scene_of(record, tmp_path)
    cfg = InputSpec(lane_points=P, causal_len=3, causal_interval=10, lane_graph=True)
    out = build_sample(scene, 5, cfg, 0.0, np.random.default_rng(0))  # frames -15 and -5 are padding
    assert out["frame_mask"].tolist() == [False, False, True]
    for key in ADJACENCY_KEYS:
        assert not out[key][:2].any() and out[key][2].sum() == 1
    plain = build_sample(scene, 5, InputSpec(lane_points=P, causal_len=3, causal_interval=10), 0.0,
                         np.random.default_rng(0))
    assert not set(ADJACENCY_KEYS) & set(plain)
    assert set(plain) == set(out) - set(ADJACENCY_KEYS)

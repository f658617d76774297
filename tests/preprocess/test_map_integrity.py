"""Maps checked for integrity: a map cut between elements still parses, so the references its elements make to ids
the map lacks are counted, recorded in the maps manifest, warned about once (on_error=skip) or fail in one line
(on_error=raise, more than MAX_DANGLING_FRACTION of them). Counts are checked against a walk of every GlobalId the
cut file's elements hold (protobuf descriptors), and for nuPlan against SQL over the GeoPackage."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import pytest
from google.protobuf.message import DecodeError
from preprocess_helpers import preprocess_config

from core.errors import InputError
from pipelines.datasets.lyft import map_pb
from pipelines.datasets.nuplan.map_reader import read_map
from pipelines.preprocess.driver import ConversionError, run
from pipelines.preprocess.units import MAX_DANGLING_FRACTION

# the protobuf field holding a reference -> the kind the reader counts it under
FIELD_KIND = {"lanes_ahead": "successor", "adjacent_lane_change_left": "left", "adjacent_lane_change_right": "right",
              "traffic_controls": "traffic_control", "face_states": "light_face", "traffic_lights": "crosswalk_light"}


def sample_fragment(sample_root: Path) -> tuple[bytes, map_pb.MapFragment]:
    data = (sample_root / "lyft/semantic_map/semantic_map.pb").read_bytes()
    return data, map_pb.MapFragment.FromString(data)


def cut_map(sample_root: Path, tmp_path: Path, elements: int) -> Path:
    """The sample's map cut after its first ``elements`` elements: a prefix of the file's bytes that still parses."""
    data, fragment = sample_fragment(sample_root)
    cut = map_pb.MapFragment(name=fragment.name, elements=fragment.elements[:elements]).SerializeToString()
    assert data.startswith(cut) and len(cut) < len(data)
    path = tmp_path / "semantic_map.pb"
    path.write_bytes(cut)
    return path


def global_ids(message, field_name: str = ""):
    """(field name, id) of every set GlobalId under ``message``, at any depth."""
    if message.DESCRIPTOR.name == "GlobalId":
        if message.id:
            yield field_name, message.id.decode()
        return
    for descriptor, value in message.ListFields():
        if descriptor.message_type is not None:
            for item in value if descriptor.is_repeated else [value]:
                yield from global_ids(item, descriptor.name)


def independent_count(path: Path) -> tuple[int, int, dict[str, int]]:
    """(references, dangling, dangling per kind) over the ids every element of the file names but its own."""
    elements = map_pb.MapFragment.FromString(path.read_bytes()).elements
    known = {e.id.id.decode() for e in elements}
    refs = [(FIELD_KIND[name], ident) for e in elements for name, ident in global_ids(e.element)]
    dangling = [kind for kind, ident in refs if ident not in known]
    return len(refs), len(dangling), {kind: dangling.count(kind) for kind in set(FIELD_KIND.values())}


def convert(sample_root: Path, map_path: Path, out: Path, on_error: str = "skip") -> int:
    """The sample's validate split converted with ``map_path`` as its semantic map."""
    return run(preprocess_config("dataset=lyft", f"dataset.root={sample_root / 'lyft'}",
                                 f"dataset.map_path={map_path}", "dataset.splits=[validate]", f"out_dir={out}",
                                 f"on_error={on_error}"))


def integrity(out: Path) -> dict:
    entries = json.loads((out / "lyft/maps/manifest.json").read_text())["integrity"]
    assert list(entries) == ["map-lyft_semantic_map"]
    return entries["map-lyft_semantic_map"]


def warnings(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("warning: ")]


def test_intact_sample_map_records_zero_dangling(sample_root, tmp_path, capsys):
    pb = tmp_path / "semantic_map.pb"
    shutil.copyfile(sample_root / "lyft/semantic_map/semantic_map.pb", pb)
    assert convert(sample_root, pb, tmp_path / "out") == 0
    entry = integrity(tmp_path / "out")
    references, dangling, _ = independent_count(pb)
    assert (entry["references"], entry["dangling"], dangling) == (references, 0, 0)
    assert references > 0 and entry["warning"] is None
    assert all(kind["dangling"] == 0 for kind in entry["by_kind"].values())
    assert warnings(capsys.readouterr().err) == []


def test_map_cut_between_elements_is_counted_and_warned_once(sample_root, tmp_path, capsys):
    """The issue's cut: after 103 of the sample's elements (lanes only: the crosswalks and lights come later)."""
    pb = cut_map(sample_root, tmp_path, 103)
    references, dangling, by_kind = independent_count(pb)
    assert dangling > MAX_DANGLING_FRACTION * references  # a cut of this size is over the threshold
    assert convert(sample_root, pb, tmp_path / "out", "skip") == 0
    entry = integrity(tmp_path / "out")
    assert (entry["references"], entry["dangling"]) == (references, dangling)
    assert {kind: r["dangling"] for kind, r in entry["by_kind"].items()} == by_kind
    lines = warnings(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0] == f"warning: {entry['warning']}"
    assert lines[0].startswith(f"warning: {pb}: {dangling} of {references} references ")
    lanes = sum(e.element.WhichOneof("element") == "lane" for e in map_pb.MapFragment.FromString(pb.read_bytes())
                .elements)
    manifest = json.loads((tmp_path / "out/lyft/maps/manifest.json").read_text())
    assert manifest["rows"] == {"lanes": lanes, "crosswalks": 0, "intersections": 0} and manifest["skipped"] == []

    with pytest.raises(ConversionError) as err:  # a rerun under raise: the map unit is done, and still fails
        convert(sample_root, pb, tmp_path / "out", "raise")
    assert str(err.value).startswith(f"{pb}: {dangling} of {references} references ")


def test_map_cut_between_elements_fails_in_one_line_under_raise(sample_root, tmp_path):
    pb = cut_map(sample_root, tmp_path, 103)
    with pytest.raises(ConversionError) as err:
        convert(sample_root, pb, tmp_path / "out", "raise")
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{pb}: ") and "on_error=raise" in message
    assert not (tmp_path / "out/lyft/validate/manifest.json").exists()  # stopped at the map, before the scenes


def test_a_few_dangling_references_convert_under_raise_with_the_warning(sample_root, tmp_path, capsys):
    """The last element (a light's face) lost: one reference of the map's hundreds, under the threshold."""
    _, fragment = sample_fragment(sample_root)
    pb = cut_map(sample_root, tmp_path, len(fragment.elements) - 1)
    references, dangling, _ = independent_count(pb)
    assert 0 < dangling <= MAX_DANGLING_FRACTION * references
    assert convert(sample_root, pb, tmp_path / "out", "raise") == 0
    assert (integrity(tmp_path / "out")["dangling"], len(warnings(capsys.readouterr().err))) == (dangling, 1)


def test_an_empty_map_file_is_a_cut_map(sample_root, tmp_path, capsys):
    """Zero bytes parse as a map without elements: no references at all counts as cut."""
    pb = tmp_path / "semantic_map.pb"
    pb.write_bytes(b"")
    with pytest.raises(ConversionError, match="0 references"):
        convert(sample_root, pb, tmp_path / "a", "raise")
    assert convert(sample_root, pb, tmp_path / "b", "skip") == 0
    assert integrity(tmp_path / "b")["references"] == 0 and len(warnings(capsys.readouterr().err)) == 1


def test_a_map_that_does_not_parse_stays_one_line(sample_root, tmp_path):
    """Cut 3 bytes into an element: protobuf refuses it; the map unit and every scene unit are skipped with the
    reason, so the split is lost (skip) or the run stops (raise), either in one line."""
    pb = cut_map(sample_root, tmp_path, 103)
    pb.write_bytes((sample_root / "lyft/semantic_map/semantic_map.pb").read_bytes()[:pb.stat().st_size + 3])
    with pytest.raises(DecodeError):
        map_pb.MapFragment.FromString(pb.read_bytes())
    reason = f"{pb}: not a Lyft semantic map (DecodeError)"
    with pytest.raises(ConversionError) as err:
        convert(sample_root, pb, tmp_path / "a", "raise")
    assert str(err.value) == reason
    with pytest.raises(InputError) as err:
        convert(sample_root, pb, tmp_path / "b", "skip")
    assert "\n" not in str(err.value) and f"split 'validate' lost, nothing of it converted ({reason})" in str(err.value)


def sql_dangling(gpkg: Path) -> dict[str, tuple[int, int]]:
    """(references, dangling) per kind, counted by SQLite over the GeoPackage's tables (opened read-only)."""
    db = sqlite3.connect(f"file:{gpkg}?mode=ro", uri=True)

    def count(table: str, column: str, target: str) -> tuple[int, int]:
        total = db.execute(f"SELECT COUNT({column}) FROM {table}").fetchone()[0]
        missing = db.execute(f"SELECT COUNT(*) FROM {table} WHERE {column} IS NOT NULL AND {column} NOT IN "
                             f"(SELECT fid FROM {target})").fetchone()[0]
        return total, missing

    def add(*pairs: tuple[int, int]) -> tuple[int, int]:
        return sum(p[0] for p in pairs), sum(p[1] for p in pairs)

    widths = "gen_lane_connectors_scaled_width_polygons"
    out = {
        "successor": count("lane_connectors", "entry_lane_fid", "lanes_polygons"),
        "predecessor": count("lane_connectors", "exit_lane_fid", "lanes_polygons"),
        "boundary": add(*(count(t, c, "boundaries") for t in ("lanes_polygons", widths)
                          for c in ("left_boundary_fid", "right_boundary_fid"))),
        "owner": add(count("baseline_paths", "lane_fid", "lanes_polygons"),
                     count("baseline_paths", "lane_connector_fid", "lane_connectors"),
                     count(widths, "lane_connector_fid", "lane_connectors")),
    }
    db.close()
    return out


def test_nuplan_map_references_match_sql(sample_root, tmp_path):
    """The intact sample maps dangle nothing; lanes and boundaries deleted from a copy dangle what SQL counts."""
    for gpkg in sorted((sample_root / "nuplan/maps").glob("*/*/map.gpkg")):
        refs = read_map(gpkg, 20, 20, gpkg.parts[-3]).meta["references"]
        assert {k: (r["references"], r["dangling"]) for k, r in refs.items()} == sql_dangling(gpkg)
        assert all(r["references"] > 0 and r["dangling"] == 0 for r in refs.values())
    copy = tmp_path / "map.gpkg"
    shutil.copyfile(gpkg, copy)
    db = sqlite3.connect(copy)
    db.execute("DELETE FROM lanes_polygons WHERE fid % 5 = 0")
    db.execute("DELETE FROM boundaries WHERE fid % 7 = 0")
    db.commit()
    db.close()
    refs = read_map(copy, 20, 20, "cut").meta["references"]
    expected = sql_dangling(copy)
    assert {k: (r["references"], r["dangling"]) for k, r in refs.items()} == expected
    assert all(dangling > 0 for _, dangling in expected.values())

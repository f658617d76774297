"""What nuPlan's closed-loop metrics need, as the readers give it, against the source read independently: static
objects and routes from the log with plain sqlite3, speed limits, polygons, roadblock ids and intersections from the
GeoPackage (itself SQLite) with its geometry blobs decoded here. Bad inputs are copies with one thing changed."""

from __future__ import annotations

import contextlib
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import shapely
from sqlite_helpers import changed_copy, query

from core.scene import STATIC_CATEGORIES, Category
from pipelines.datasets.nuplan import schema
from pipelines.datasets.nuplan.map_reader import read_map, resolve_map
from pipelines.datasets.nuplan.reader import STATIC_OBJECT_CATEGORIES, read_log
from pipelines.sample.generate import SampleOptions, generate

RATE_HZ = 10.0
STATIC_CODE = {"traffic_cone": 3, "barrier": 4, "czone_sign": 5, "generic_object": 6}  # written out
AGENT_NAMES = {"vehicle", "bicycle", "pedestrian"}
WIDTHS = "gen_lane_connectors_scaled_width_polygons"


@pytest.fixture(scope="module")
def nuplan_root(tmp_path_factory) -> Path:
    """Two logs of five scenes: log 0 passes a road-works site, log 1 does not."""
    out = tmp_path_factory.mktemp("nuplan_metric_inputs")
    generate(SampleOptions(lyft_train_scenes=1, lyft_validate_scenes=0, nuplan_logs=2, nuplan_scenes_per_log=5,
                           out=out), progress=False)
    return out / "nuplan"


@pytest.fixture(scope="module")
def logs(nuplan_root) -> list[Path]:
    return sorted((nuplan_root / "nuplan-v1.1" / "splits" / "mini").glob("*.db"))


@pytest.fixture(scope="module")
def map_path(nuplan_root, logs) -> Path:
    return resolve_map(nuplan_root / "maps", read_log(logs[0], "mini", RATE_HZ, 1)[2])


def geometry(blob: bytes) -> shapely.Geometry:
    """A GeoPackage geometry blob: 8-byte header, an envelope sized by flags bits 1-3, then WKB."""
    envelope = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}[(blob[3] >> 1) & 7]
    return shapely.from_wkb(bytes(blob[8 + envelope:]))


def static_boxes(db: Path, scene_name: str) -> dict[int, set[tuple]]:
    """lidar_pc timestamp -> {(x, y, yaw, length, width, category code)} of the static-category boxes of a scene."""
    rows = query(db, "SELECT lp.timestamp, b.x, b.y, b.yaw, b.length, b.width, c.name FROM lidar_box b "
                     "JOIN track t ON t.token = b.track_token JOIN category c ON c.token = t.category_token "
                     "JOIN lidar_pc lp ON lp.token = b.lidar_pc_token JOIN scene s ON s.token = lp.scene_token "
                     "WHERE s.name = ?", (scene_name,))
    out: dict[int, set[tuple]] = {}
    for stamp, x, y, yaw, length, width, name in rows:
        if name in STATIC_CODE:
            out.setdefault(stamp, set()).add((x, y, np.float32(yaw), np.float32(length), np.float32(width),
                                              STATIC_CODE[name]))
    return out


# ------------------------------------------------------------------------------------------------- logs


def test_static_categories_are_the_devkits():
    assert set(STATIC_OBJECT_CATEGORIES) == set(schema.CATEGORIES) - AGENT_NAMES
    assert {int(c) for c in STATIC_OBJECT_CATEGORIES.values()} == set(STATIC_CODE.values())
    assert {int(c) for c in STATIC_CATEGORIES} == set(STATIC_CODE.values())
    assert [Category.VEHICLE, Category.PEDESTRIAN, Category.CYCLIST] == [0, 1, 2]  # the model's values unchanged


def test_static_objects_are_the_boxes_of_static_categories(logs):
    seen = set()
    for db in logs:
        for rec in read_log(db, "mini", RATE_HZ, 1)[0]:
            want = static_boxes(db, rec.scene_id.split("/")[1])
            for frame, stamp in enumerate((rec.timestamp_ns // 1000).tolist()):
                mine = np.flatnonzero(rec.static_frame == frame)
                got = {(*rec.static_xy[i], rec.static_yaw[i], *rec.static_extent[i], int(rec.static_category[i]))
                       for i in mine}
                assert got == want.get(stamp, set()), (rec.scene_id, frame)
            assert not np.isin(rec.agent_category, list(STATIC_CODE.values())).any()  # agents stay agents
            assert np.all(np.diff(rec.static_frame) >= 0)
            pairs = rec.static_frame.astype(np.int64) * 1_000_000 + rec.static_track
            assert len(np.unique(pairs)) == len(pairs)
            seen |= set(rec.static_category.tolist())
    assert seen == set(STATIC_CODE.values())  # the sample has every static category (log 0's road works)


def test_route_is_the_scenes_roadblock_ids(logs):
    for db in logs:
        want = {name: tuple(ids.split(" ")) for name, ids in query(db, "SELECT name, roadblock_ids FROM scene")}
        records = read_log(db, "mini", RATE_HZ, 1)[0]
        assert len(records) == len(want)
        for rec in records:
            assert rec.route_roadblocks == want[rec.scene_id.split("/")[1]] and len(rec.route_roadblocks) > 0


def test_a_scene_without_route_reads_as_an_empty_route(logs, tmp_path):
    db = changed_copy(logs[0], tmp_path, "UPDATE scene SET roadblock_ids = NULL WHERE name = 'scene-0001'",
                      "UPDATE scene SET roadblock_ids = '' WHERE name = 'scene-0002'")
    routes = {r.scene_id.split("/")[1]: r.route_roadblocks for r in read_log(db, "mini", RATE_HZ, 1)[0]}
    assert routes["scene-0001"] == () and routes["scene-0002"] == () and routes["scene-0000"]
    without = tmp_path / "without" / db.name
    without.parent.mkdir()
    shutil.copyfile(db, without)
    with contextlib.closing(sqlite3.connect(without)) as conn:
        conn.execute("ALTER TABLE scene DROP COLUMN roadblock_ids")
    assert all(r.route_roadblocks == () for r in read_log(without, "mini", RATE_HZ, 1)[0])


# ------------------------------------------------------------------------------------------------- maps


def source_lanes(gpkg: Path) -> dict[str, tuple]:
    """lane id -> (speed limit or None, polygon, roadblock id) from the GeoPackage's own tables."""
    lanes = query(gpkg, "SELECT 'lane_' || fid, speed_limit_mps, geom, lane_group_fid FROM lanes_polygons")
    connectors = query(gpkg, "SELECT 'connector_' || c.fid, c.speed_limit_mps, w.geom, c.lane_group_connector_fid "
                             f"FROM lane_connectors c LEFT JOIN {WIDTHS} w ON w.lane_connector_fid = c.fid")
    return {ident: (limit, None if blob is None else geometry(blob), None if rb is None else str(rb))
            for ident, limit, blob, rb in lanes + connectors}


def test_speed_limits_polygons_and_roadblocks_are_the_maps(map_path):
    rec = read_map(map_path, 20, 13, "m")
    want = source_lanes(map_path)
    assert set(rec.lane_id.tolist()) == set(want)
    nulls = 0
    for i, ident in enumerate(rec.lane_id.tolist()):
        limit, polygon, roadblock = want[ident]
        if limit is None:
            nulls += 1
            assert np.isnan(rec.lane_speed_limit[i])
        else:
            assert rec.lane_speed_limit[i] == limit
        assert shapely.equals_exact(rec.lane_polygon[i], polygon, tolerance=0.0), ident  # the stored polygon
        assert roadblock is not None and rec.lane_roadblock[i] == roadblock
    assert 0 < nulls < len(want)  # the sample leaves some unmapped, as the release does
    assert rec.meta["warnings"] == [f"{map_path}: {nulls} of {len(want)} lanes and lane connectors have no speed "
                                    "limit (speed_limit_mps NULL): stored NaN"]
    roadblocks = {str(f) for (f,) in query(map_path, "SELECT fid FROM lane_groups_polygons UNION "
                                                     "SELECT fid FROM lane_group_connectors")}
    assert set(rec.lane_roadblock.tolist()) <= roadblocks


def test_intersections_are_the_layers_polygons(map_path):
    rec = read_map(map_path, 20, 13, "m")
    want = {f"intersection_{fid}": geometry(blob) for fid, blob in query(map_path, "SELECT fid, geom FROM "
                                                                                   "intersections")}
    assert len(want) > 0 and rec.intersection_id.tolist() == list(want)
    for ident, polygon in zip(rec.intersection_id.tolist(), rec.intersection_polygon, strict=True):
        assert shapely.equals_exact(polygon, want[ident], tolerance=0.0)


def test_a_map_without_speed_limits_says_so_in_one_line(map_path, tmp_path):
    gpkg = tmp_path / "map.gpkg"
    shutil.copyfile(map_path, gpkg)
    with contextlib.closing(sqlite3.connect(gpkg)) as conn:
        for name in ("ST_IsEmpty", "ST_MinX", "ST_MaxX", "ST_MinY", "ST_MaxY"):  # the GPKG's R-tree triggers call
            conn.create_function(name, 1, lambda _: 0)  # them; no geometry changes here
        conn.execute("ALTER TABLE lanes_polygons DROP COLUMN speed_limit_mps")
        conn.execute("UPDATE lane_connectors SET speed_limit_mps = NULL")
        conn.commit()
    rec = read_map(gpkg, 20, 13, "m")
    assert np.isnan(rec.lane_speed_limit).all() and len(rec.lane_speed_limit) == len(rec.lane_id) > 0
    (warning,) = rec.meta["warnings"]
    assert "\n" not in warning and warning.startswith(str(gpkg))
    assert f"{len(rec.lane_id)} of {len(rec.lane_id)}" in warning and "no speed_limit_mps column in lanes_polygons" \
        in warning

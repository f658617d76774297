"""What nuPlan's metrics need, from the sample's SQLite log and GeoPackage through the shards and back
(``shard_reader``), each field checked against the source read with sqlite3 here; Lyft stores none of it; old-schema
shards are refused in one line and converted again; a scene without a route or a map without speed limits is one
warning line per converted file."""

from __future__ import annotations

import contextlib
import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import shapely
from preprocess_helpers import preprocess_config
from sqlite_helpers import query

from core.errors import InputError
from pipelines.preprocess import driver
from pipelines.preprocess.shard_reader import load_maps, part_names, read_manifest, read_part
from pipelines.preprocess.shards import SCHEMA_VERSION

STATIC_CODE = {"traffic_cone": 3, "barrier": 4, "czone_sign": 5, "generic_object": 6}  # written out
WIDTHS = "gen_lane_connectors_scaled_width_polygons"


def geometry(blob: bytes) -> shapely.Geometry:
    """A GeoPackage geometry blob: 8-byte header, an envelope sized by flags bits 1-3, then WKB."""
    envelope = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}[(blob[3] >> 1) & 7]
    return shapely.from_wkb(bytes(blob[8 + envelope:]))


def nuplan_config(root: Path, out: Path, *extra: str):
    return preprocess_config("dataset=nuplan", f"dataset.root={root}", f"dataset.maps_root={root / 'maps'}",
                             f"out_dir={out}", *extra)


@pytest.fixture(scope="module")
def nuplan(shards) -> Path:
    return shards / "nuplan"


@pytest.fixture(scope="module")
def release(shards) -> Path:
    return shards.parent / "sample" / "nuplan"


@pytest.fixture(scope="module")
def scenes(nuplan) -> dict[str, tuple[str, object]]:
    """scene id -> (map id, SceneArrays) of the nuPlan shards, as every reader reads them."""
    maps = load_maps(nuplan, 20, 13)
    split = nuplan / "mini"
    return {sid: (mid, scene) for name in part_names(split) for sid, mid, scene in read_part(split, name, maps)}


def gpkg_of(release: Path, map_id: str) -> Path:
    (path,) = (release / "maps" / map_id).glob("*/map.gpkg")
    return path


def test_static_objects_round_trip(release, nuplan, scenes):
    (db,) = (release / "nuplan-v1.1/splits/mini").glob("*.db")
    rows = query(db, "SELECT lp.timestamp, b.x, b.y, b.yaw, b.length, b.width, c.name FROM lidar_box b "
                     "JOIN track t ON t.token = b.track_token JOIN category c ON c.token = t.category_token "
                     "JOIN lidar_pc lp ON lp.token = b.lidar_pc_token")
    by_stamp: dict[int, set] = {}
    for stamp, x, y, yaw, length, width, name in rows:
        if name in STATIC_CODE:
            by_stamp.setdefault(stamp, set()).add((x, y, np.float32(yaw), np.float32(length), np.float32(width),
                                                   STATIC_CODE[name]))
    frames = pd.read_parquet(nuplan / "mini" / "frames")
    categories = set()
    for scene_id, (_, scene) in scenes.items():
        stamps = frames[frames.scene_id == scene_id].sort_values("frame_index").timestamp_ns // 1000  # lidar_pc's
        assert len(stamps) == scene.num_frames
        for frame, stamp in enumerate(stamps.tolist()):
            rows_at = scene.static_rows(frame)
            got = {(*scene.static_xy[i], scene.static_yaw[i], *scene.static_extent[i], int(scene.static_category[i]))
                   for i in range(rows_at.start, rows_at.stop)}
            assert got == by_stamp.get(stamp, set()), (scene_id, frame)
        categories |= set(scene.static_category.tolist())
    assert categories == set(STATIC_CODE.values())


def test_agents_hold_no_static_object(nuplan, scenes):
    agents = pd.read_parquet(nuplan / "mini" / "agents")
    assert set(agents.category) <= {0, 1, 2}
    for _, scene in scenes.values():
        assert set(np.unique(scene.agent_category).tolist()) <= {0, 1, 2}


def test_routes_round_trip(release, scenes):
    (db,) = (release / "nuplan-v1.1/splits/mini").glob("*.db")
    want = {f"{db.stem}/{name}": tuple(ids.split(" ")) for name, ids in query(db, "SELECT name, roadblock_ids "
                                                                                  "FROM scene")}
    assert {sid: scene.route_roadblocks for sid, (_, scene) in scenes.items()} == want


def test_lane_speed_limits_polygons_roadblocks_and_intersections_round_trip(release, nuplan, scenes):
    maps = load_maps(nuplan, 20, 13)
    assert set(maps) == {map_id for map_id, _ in scenes.values()}  # the maps the logs use
    for map_id, m in maps.items():
        gpkg = gpkg_of(release, map_id)
        source = {f"lane_{fid}": (limit, geometry(blob), str(rb)) for fid, limit, blob, rb in query(
            gpkg, "SELECT fid, speed_limit_mps, geom, lane_group_fid FROM lanes_polygons")}
        source |= {f"connector_{fid}": (limit, geometry(blob), str(rb)) for fid, limit, blob, rb in query(
            gpkg, f"SELECT c.fid, c.speed_limit_mps, w.geom, c.lane_group_connector_fid FROM lane_connectors c "
                  f"JOIN {WIDTHS} w ON w.lane_connector_fid = c.fid")}
        assert set(m.lane_index) == set(source)
        assert len(m.lane_speed_limit) == len(m.lane_polygons) == len(m.lane_roadblock) == len(source)
        for lane, row in m.lane_index.items():
            limit, polygon, roadblock = source[lane]
            assert (np.isnan(m.lane_speed_limit[row]) if limit is None else m.lane_speed_limit[row] == limit), lane
            assert shapely.equals_exact(m.lane_polygons[row], polygon, tolerance=0.0), lane
            assert m.lane_roadblock[row] == roadblock
        assert 0 < np.isnan(m.lane_speed_limit).sum() < len(source)
        areas = {f"intersection_{fid}": geometry(blob) for fid, blob in query(gpkg, "SELECT fid, geom FROM "
                                                                                    "intersections")}
        assert m.intersection_ids == tuple(areas) and len(areas) > 0
        for ident, polygon in zip(m.intersection_ids, m.intersections, strict=True):
            assert shapely.equals_exact(polygon, areas[ident], tolerance=0.0)


def test_the_route_names_roadblocks_of_the_scenes_map(nuplan, scenes):
    maps = load_maps(nuplan, 20, 13)
    for map_id, scene in scenes.values():
        assert set(scene.route_roadblocks) <= set(maps[map_id].lane_roadblock.tolist())


def test_lyft_stores_none_of_it(shards):
    lyft = shards / "lyft"
    maps = load_maps(lyft, 20, 13)
    for m in maps.values():
        n = len(m.lane_index)
        assert n > 0 and np.isnan(m.lane_speed_limit).all() and len(m.lane_speed_limit) == n
        assert list(m.lane_polygons) == [None] * n and list(m.lane_roadblock) == [None] * n
        assert len(m.intersections) == 0 and m.intersection_ids == ()
    for split in ("train", "validate"):
        assert len(pd.read_parquet(lyft / split / "static_objects")) == 0
        assert pd.read_parquet(lyft / split / "scenes").route_roadblock_ids.isna().all()
        for name in part_names(lyft / split):
            for _, _, scene in read_part(lyft / split, name, maps):
                assert scene.route_roadblocks == () and len(scene.static_frame) == 0
    manifest = read_manifest(lyft / "train")
    assert manifest["schema_version"] == SCHEMA_VERSION and manifest["warnings"] == []


def test_old_schema_shards_are_refused_in_one_line_and_converted_again(release, tmp_path, monkeypatch, capsys):
    old = SCHEMA_VERSION - 1
    monkeypatch.setattr(driver, "SCHEMA_VERSION", old)  # what the code before the bump wrote
    assert driver.run(nuplan_config(release, tmp_path)) == 0
    out = tmp_path / "nuplan"
    assert json.loads((out / "mini" / "manifest.json").read_text())["schema_version"] == old
    for split_dir in (out / "mini", out / "maps"):
        with pytest.raises(InputError) as err:
            read_manifest(split_dir)
        message = str(err.value)
        assert "\n" not in message and f"schema {old}" in message and "rerun `make preprocess`" in message
    with pytest.raises(InputError, match=f"schema {old}"):
        load_maps(out, 20, 13)
    monkeypatch.undo()
    records = {p.name: p.read_text() for p in (out / "_units").glob("*.json")}
    capsys.readouterr()
    assert driver.run(nuplan_config(release, tmp_path)) == 0  # every unit converts again
    assert all((out / "_units" / name).read_text() != text for name, text in records.items())
    assert read_manifest(out / "mini")["schema_version"] == SCHEMA_VERSION
    assert len(load_maps(out, 20, 13)) == 1


def test_a_scene_without_route_or_speed_limits_is_one_warning_per_file(release, tmp_path, capsys):
    root = tmp_path / "nuplan"
    shutil.copytree(release, root)
    (db,) = (root / "nuplan-v1.1/splits/mini").glob("*.db")
    with contextlib.closing(sqlite3.connect(db)) as conn:
        conn.execute("UPDATE scene SET roadblock_ids = NULL WHERE name = 'scene-0001'")
        conn.execute("UPDATE scene SET roadblock_ids = '' WHERE name = 'scene-0003'")
        conn.commit()
    capsys.readouterr()
    assert driver.run(nuplan_config(root, tmp_path / "out")) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err
    warnings = [line for line in err.splitlines() if line.startswith("warning: ")]
    route = [w for w in warnings if "no route" in w]
    assert route == [f"warning: {db}: 2 of 5 scenes have no route (scene.roadblock_ids NULL or empty; first "
                     f"{db.stem}/scene-0001): stored with an empty route"]
    limits = [w for w in warnings if "speed limit" in w]
    gpkg = gpkg_of(root, query(db, "SELECT map_version FROM log")[0][0])  # the log's map, the one converted
    nulls = query(gpkg, "SELECT (SELECT count(*) FROM lanes_polygons WHERE speed_limit_mps IS NULL) + "
                        "(SELECT count(*) FROM lane_connectors WHERE speed_limit_mps IS NULL)")[0][0]
    lanes = query(gpkg, "SELECT (SELECT count(*) FROM lanes_polygons) + (SELECT count(*) FROM lane_connectors)")[0][0]
    assert 0 < nulls < lanes  # the sample leaves some limits NULL, as the release does
    assert limits == [f"warning: {gpkg}: {nulls} of {lanes} lanes and lane connectors have no speed limit "
                      "(speed_limit_mps NULL): stored NaN"]
    out = tmp_path / "out" / "nuplan"
    assert route[0].removeprefix("warning: ") in read_manifest(out / "mini")["warnings"]
    assert read_manifest(out / "maps")["warnings"] == [limits[0].removeprefix("warning: ")]
    scenes = pd.read_parquet(out / "mini" / "scenes").set_index("scene_id")
    assert scenes.loc[f"{db.stem}/scene-0001"].route_roadblock_ids.tolist() == []
    assert scenes.loc[f"{db.stem}/scene-0003"].route_roadblock_ids.tolist() == []
    assert len(scenes.loc[f"{db.stem}/scene-0000"].route_roadblock_ids) > 0
    maps = load_maps(out, 20, 13)
    read = {sid: s for name in part_names(out / "mini") for sid, _, s in read_part(out / "mini", name, maps)}
    assert read[f"{db.stem}/scene-0001"].route_roadblocks == () and read[f"{db.stem}/scene-0000"].route_roadblocks
    assert driver.run(nuplan_config(root, tmp_path / "out")) == 0  # resumed: nothing converts, nothing is said again
    assert "warning: " not in capsys.readouterr().err

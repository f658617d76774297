"""The nuPlan reader against its source: every expectation is recomputed here with plain sqlite3 queries
on the log (and on the GeoPackage, itself SQLite), not with the reader's own code, so a wrong join,
resampling rule or mapping shows up. Bad inputs are copies of a small generated log with one thing broken.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import pytest
import shapely
from sqlite_helpers import changed_copy, query

from core.scene import resample_polyline
from pipelines.datasets.nuplan import schema
from pipelines.datasets.nuplan.map_reader import drivable_area, read_map, resolve_map
from pipelines.datasets.nuplan.reader import AGENT_CATEGORIES, LIGHT_STATES, USED_COLUMNS, read_log, resample_by_time
from pipelines.sample.generate import SampleOptions, generate

RATE_HZ = 10.0
AGENT_CODE = {"vehicle": 0, "pedestrian": 1, "bicycle": 2}  # Category values, written out
STATE_CODE = {"unknown": 0, "green": 1, "yellow": 2, "red": 3}  # LightState values, written out
LANE_POINTS, CROSSWALK_POINTS = 20, 13
WIDTHS = "gen_lane_connectors_scaled_width_polygons"
BOXES = ("SELECT b.lidar_pc_token, b.x, b.y, b.yaw, b.length, b.width, c.name, b.track_token "
         "FROM lidar_box b JOIN track t ON t.token = b.track_token "
         "JOIN category c ON c.token = t.category_token")
LIGHTS = "SELECT lidar_pc_token, lane_connector_id, status FROM traffic_light_status"


@pytest.fixture(scope="session")
def nuplan_root(tmp_path_factory) -> Path:
    """One log of five 20 s scenes and the four maps (about 15 s to generate)."""
    out = tmp_path_factory.mktemp("nuplan_reader")
    options = SampleOptions(lyft_train_scenes=1, lyft_validate_scenes=0, nuplan_logs=1,
                            nuplan_scenes_per_log=5, out=out)
    generate(options, progress=False)
    return out / "nuplan"


@pytest.fixture(scope="session")
def log_db(nuplan_root) -> Path:
    (db,) = sorted((nuplan_root / "nuplan-v1.1" / "splits" / "mini").glob("*.db"))
    return db


@pytest.fixture(scope="session")
def read(log_db):
    return read_log(log_db, "mini", RATE_HZ, 1)


@pytest.fixture(scope="session")
def map_path(nuplan_root, read) -> Path:
    return resolve_map(nuplan_root / "maps", read[2])


def tokens_sql(tokens: list[bytes]) -> str:
    return ", ".join(f"x'{t.hex()}'" for t in tokens)


def scene_pcs(db: Path, scene_name: str) -> list[tuple]:
    """(timestamp, token, ego x, y, qw, qx, qy, qz) of a scene's lidar_pcs in time order."""
    return query(db, "SELECT lp.timestamp, lp.token, e.x, e.y, e.qw, e.qx, e.qy, e.qz FROM lidar_pc lp "
                     "JOIN scene s ON s.token = lp.scene_token "
                     "JOIN ego_pose e ON e.token = lp.ego_pose_token "
                     "WHERE s.name = ? ORDER BY lp.timestamp", (scene_name,))


def expected_times(stamps_us: list[int], rate_hz: float) -> list[int]:
    """The nearest stamp strictly within half a period of each target, by brute force."""
    period = 1e6 / rate_hz
    chosen, k = [], 0
    while stamps_us[0] + k * period <= stamps_us[-1]:
        target = stamps_us[0] + k * period
        best = min(stamps_us, key=lambda s: abs(s - target))
        if abs(best - target) < period / 2:
            chosen.append(best)
        k += 1
    return chosen


def rows_by_lidar_pc(db: Path, sql: str) -> dict[bytes, list[tuple]]:
    """A whole table fetched once, grouped by its first column (the lidar_pc token)."""
    out: dict[bytes, list[tuple]] = {}
    for row in query(db, sql):
        out.setdefault(row[0], []).append(row[1:])
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def yaw_of(qw: float, qx: float, qy: float, qz: float) -> float:
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    return math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def record_of(records, name: str):
    (rec,) = [r for r in records if r.scene_id.endswith("/" + name)]
    return rec


# --------------------------------------------------------------------------------------------- logs


def test_reader_constants_follow_the_release_schema():
    for table, columns in USED_COLUMNS.items():
        assert set(columns) <= {column[0] for column in schema.TABLES[table]}, table
    assert set(LIGHT_STATES) == set(schema.TRAFFIC_LIGHT_STATUSES)
    assert set(AGENT_CATEGORIES) <= set(schema.CATEGORIES)


def test_scenes_ids_and_map(read, log_db):
    records, skipped, map_name = read
    names = [row[0] for row in query(log_db, "SELECT name FROM scene ORDER BY name")]
    assert skipped == []
    assert [r.scene_id for r in records] == [f"{log_db.stem}/{n}" for n in names]
    assert map_name == query(log_db, "SELECT map_version FROM log")[0][0]
    assert all(r.map_id == map_name and r.source == str(log_db) for r in records)


def test_ego_poses_are_the_nearest_lidar_pcs(read, log_db):
    for rec in read[0]:
        pcs = scene_pcs(log_db, rec.scene_id.split("/")[1])
        times = expected_times([p[0] for p in pcs], RATE_HZ)
        assert rec.timestamp_ns.tolist() == [t * 1000 for t in times]
        by_time = {p[0]: p for p in pcs}
        rows = [by_time[t] for t in times]
        assert rec.ego_xy.dtype == np.float64
        np.testing.assert_array_equal(rec.ego_xy, [(p[2], p[3]) for p in rows])
        np.testing.assert_allclose(rec.ego_yaw, [yaw_of(*p[4:]) for p in rows], rtol=0, atol=1e-9)
        assert 195 <= rec.num_frames <= 200  # 20 s at 10 Hz


def test_yaw_uses_the_normalised_quaternion(read, log_db, tmp_path):
    scaled = changed_copy(log_db, tmp_path, "UPDATE ego_pose SET qw = 3 * qw, qx = 3 * qx, qy = 3 * qy, "
                                           "qz = 3 * qz")
    for a, b in zip(read[0], read_log(scaled, "mini", RATE_HZ, 1)[0], strict=True):
        np.testing.assert_allclose(b.ego_yaw, a.ego_yaw, rtol=0, atol=1e-12)


def test_agents_are_the_lidar_boxes_of_agent_categories(read, log_db):
    boxes = rows_by_lidar_pc(log_db, BOXES)
    dropped, categories = 0, set()
    for rec in read[0]:
        pcs = {p[0]: p[1] for p in scene_pcs(log_db, rec.scene_id.split("/")[1])}
        token_of_track: dict[int, bytes] = {}
        for frame, stamp in enumerate((rec.timestamp_ns // 1000).tolist()):
            rows = boxes.get(pcs[stamp], [])
            agents = [r for r in rows if r[5] in AGENT_CODE]
            dropped += len(rows) - len(agents)
            categories |= {r[5] for r in agents}
            mine = np.flatnonzero(rec.agent_frame == frame)
            got = {(*rec.agent_xy[i], rec.agent_yaw[i], *rec.agent_extent[i], rec.agent_category[i])
                   for i in mine}
            want = {(x, y, np.float32(yaw), np.float32(length), np.float32(width), AGENT_CODE[name])
                    for x, y, yaw, length, width, name, _ in agents}
            assert got == want, (rec.scene_id, frame)
            token_at = {(r[0], r[1]): r[6] for r in agents}
            for i in mine:  # one track id per track token
                token = token_at[tuple(rec.agent_xy[i])]
                assert token_of_track.setdefault(int(rec.agent_track[i]), token) == token
        assert len(set(token_of_track.values())) == len(token_of_track)
    assert dropped > 0  # static objects were there to drop
    assert len(categories) >= 2  # the category mapping is exercised, not just one class


def test_agent_velocity_is_finite_differences(read, log_db):
    rec = read[0][0]
    t = rec.timestamp_ns * 1e-9
    track = np.bincount(rec.agent_track).argmax()  # the longest-seen track
    rows = np.flatnonzero(rec.agent_track == track)
    frames, xy, vel = rec.agent_frame[rows], rec.agent_xy[rows], rec.agent_velocity[rows]
    for k in range(1, len(rows) - 1):
        dt = t[frames[k + 1]] - t[frames[k - 1]]
        np.testing.assert_allclose(vel[k], (xy[k + 1] - xy[k - 1]) / dt, rtol=1e-5, atol=1e-4)
    stored = query(log_db, "SELECT vx, vy FROM lidar_box WHERE x = ? AND y = ?", tuple(xy[len(rows) // 2]))
    assert np.linalg.norm(np.array(stored[0]) - vel[len(rows) // 2]) < 0.5  # same quantity as the log's


def test_agent_frames_sorted_and_tracks_unique_per_frame(read):
    for rec in read[0]:
        assert np.all(np.diff(rec.agent_frame) >= 0)
        pairs = rec.agent_frame.astype(np.int64) * 1_000_000 + rec.agent_track
        assert len(np.unique(pairs)) == len(pairs)
        _, first = np.unique(rec.agent_track, return_index=True)
        assert np.all(np.diff(first) > 0)  # ids 0, 1, ... in order of first appearance


def test_traffic_lights_map_to_connector_lanes(read, log_db, map_path, tmp_path):
    """Every status (the sample has no unknown: set some); duplicates keep the highest; NULL lanes go."""
    db = changed_copy(log_db, tmp_path, "UPDATE traffic_light_status SET status = 'unknown' WHERE token IN "
                                       "(SELECT token FROM traffic_light_status ORDER BY token LIMIT 2000)",
                     "INSERT INTO traffic_light_status SELECT randomblob(8), lidar_pc_token, "
                     "lane_connector_id, 'yellow' FROM traffic_light_status "
                     "WHERE status = 'green' AND rowid % 3 = 0",
                     "UPDATE traffic_light_status SET lane_connector_id = NULL WHERE rowid % 10 = 0")
    statuses = {s for (s,) in query(db, "SELECT DISTINCT status FROM traffic_light_status")}
    assert statuses == {"green", "yellow", "red", "unknown"}
    records = read_log(db, "mini", RATE_HZ, 1)[0]
    statuses_at = rows_by_lidar_pc(db, LIGHTS)
    lanes = read_map(map_path, LANE_POINTS, CROSSWALK_POINTS, records[0].map_id)
    light_lanes = set(lanes.lane_id[lanes.lane_has_light].tolist())
    for rec in records:
        pcs = {p[0]: p[1] for p in scene_pcs(db, rec.scene_id.split("/")[1])}
        want: dict[tuple[int, str], int] = {}
        for frame, stamp in enumerate((rec.timestamp_ns // 1000).tolist()):
            for lane, status in statuses_at.get(pcs[stamp], []):
                if lane is None:
                    continue
                key = (frame, f"connector_{lane}")
                want[key] = max(want.get(key, 0), STATE_CODE[status])
        got = list(zip(rec.light_frame.tolist(), rec.light_lane.tolist(), rec.light_state.tolist(),
                       strict=True))
        assert sorted(got) == sorted((*key, state) for key, state in want.items())
        assert set(rec.light_lane.tolist()) <= light_lanes


def test_resample_by_time_rule():
    exact = np.arange(0, 1_000_001, 50_000)
    np.testing.assert_array_equal(resample_by_time(exact, 10.0), np.arange(0, 21, 2))
    # targets 0, 100k, 200k, 300k: nearest 0, 95k, 160k (40 ms off is within half a period), 310k
    np.testing.assert_array_equal(resample_by_time(np.array([0, 40_000, 95_000, 160_000, 310_000]), 10.0),
                                  [0, 2, 3, 4])
    # a gap: targets 200k and 300k have no stamp within 50 ms and are dropped
    np.testing.assert_array_equal(resample_by_time(np.array([0, 100_000, 400_000]), 10.0), [0, 1, 2])
    np.testing.assert_array_equal(resample_by_time(np.array([7]), 10.0), [0])


def test_resampling_survives_dropped_and_jittered_rows(log_db, tmp_path):
    pcs = scene_pcs(log_db, "scene-0001")
    gap = [p[1] for p in pcs[100:112]]  # 0.6 s without any sweep
    sparse = [p[1] for p in pcs[200:300:7]]
    shifted = [p[1] for p in pcs[300:400:3]]
    db = changed_copy(log_db, tmp_path, f"DELETE FROM lidar_pc WHERE token IN ({tokens_sql(gap + sparse)})",
                     f"UPDATE lidar_pc SET timestamp = timestamp + 21000 WHERE token IN ({tokens_sql(shifted)})")
    rec = record_of(read_log(db, "mini", RATE_HZ, 1)[0], "scene-0001")
    stamps = [p[0] for p in scene_pcs(db, "scene-0001")]
    assert rec.timestamp_ns.tolist() == [t * 1000 for t in expected_times(stamps, RATE_HZ)]
    dt = np.diff(rec.timestamp_ns) * 1e-9
    assert abs(np.median(dt) - 0.1) < 0.002
    assert 0.6 <= dt.max() < 0.8  # the gap: its targets had no sweep within half a period
    assert np.sort(dt)[-2] < 0.25  # elsewhere at most one target missed in a row
    assert dt.min() > 0.03  # a sweep serves one target at most: no repeated frames
    assert np.mean(np.abs(dt - 0.1) < 0.025) > 0.9
    assert 185 <= rec.num_frames < 200


# ----------------------------------------------------------------------------------------- bad input


def test_not_a_sqlite_file(tmp_path):
    path = tmp_path / "garbage.db"
    path.write_text("not a database\n")
    with pytest.raises(ValueError) as err:
        read_log(path, "mini", RATE_HZ, 1)
    assert str(err.value) == f"{path}: not a SQLite database"


@pytest.mark.parametrize(("statement", "message"), [
    ("DROP TABLE track", "missing table track"),
    ("DROP TABLE traffic_light_status", "missing table traffic_light_status"),
    ("ALTER TABLE ego_pose DROP COLUMN qz", "table ego_pose lacks column(s) qz"),
    ("ALTER TABLE lidar_box DROP COLUMN length", "table lidar_box lacks column(s) length"),
])
def test_missing_table_or_column(log_db, tmp_path, statement, message):
    db = changed_copy(log_db, tmp_path, statement)
    with pytest.raises(ValueError) as err:
        read_log(db, "mini", RATE_HZ, 1)
    assert str(err.value) == f"{db}: {message}"


@pytest.mark.parametrize("value", ["NULL", "'nan'", "9e999"])
def test_bad_ego_pose_skips_the_scene(log_db, tmp_path, value):
    first = scene_pcs(log_db, "scene-0002")[0][1]
    pose = f"(SELECT ego_pose_token FROM lidar_pc WHERE token = {tokens_sql([first])})"
    db = changed_copy(log_db, tmp_path, f"UPDATE ego_pose SET x = {value} WHERE token = {pose}")
    records, skipped, _ = read_log(db, "mini", RATE_HZ, 1)
    scene_id = f"{db.stem}/scene-0002"
    assert skipped == [(scene_id, f"{db}: scene {scene_id} has NaN, inf or missing ego poses (1 of 200 frames)")]
    assert scene_id not in [r.scene_id for r in records] and len(records) == 4


def test_short_scene_is_skipped(log_db, tmp_path):
    keep = [p[1] for p in scene_pcs(log_db, "scene-0003")[:30]]  # 1.5 s: 15 frames at 10 Hz
    db = changed_copy(log_db, tmp_path, f"DELETE FROM lidar_pc WHERE token NOT IN ({tokens_sql(keep)}) AND "
                                       "scene_token = (SELECT token FROM scene WHERE name = 'scene-0003')")
    records, skipped, _ = read_log(db, "mini", RATE_HZ, 20)
    scene_id = f"{db.stem}/scene-0003"
    assert skipped == [(scene_id, f"{db}: scene {scene_id} has 15 frames at 10 Hz, fewer than history + "
                                  f"future (20)")]
    assert len(records) == 4 and all(r.num_frames >= 20 for r in records)


def test_missing_map(nuplan_root, tmp_path):
    with pytest.raises(ValueError, match="no version for map 'no-such-map'"):
        resolve_map(nuplan_root / "maps", "no-such-map")
    maps = tmp_path / "maps"
    maps.mkdir()
    shutil.copyfile(nuplan_root / "maps" / schema.MAPS_JSON, maps / schema.MAPS_JSON)
    version = json.loads((maps / schema.MAPS_JSON).read_text())["us-ma-boston"]["version"]
    expected = maps / "us-ma-boston" / version / "map.gpkg"
    with pytest.raises(ValueError) as err:
        resolve_map(maps, "us-ma-boston")
    assert str(err.value).startswith(f"{expected}: map file not found")
    with pytest.raises(ValueError) as err:
        read_map(expected, LANE_POINTS, CROSSWALK_POINTS, "us-ma-boston")
    assert str(err.value) == f"{expected}: map file not found"
    with pytest.raises(ValueError) as err:
        resolve_map(tmp_path, "us-ma-boston")
    assert str(err.value).startswith(f"{tmp_path / schema.MAPS_JSON}: cannot read")


def test_not_a_geopackage(tmp_path):
    path = tmp_path / "map.gpkg"
    path.write_text("nope\n")
    with pytest.raises(ValueError, match=f"^{path}: not a readable GeoPackage"):
        read_map(path, LANE_POINTS, CROSSWALK_POINTS, "x")


def test_layer_in_another_crs_is_refused(map_path, tmp_path):
    gpkg = changed_copy(map_path, tmp_path,
                       "UPDATE meta SET value = 'EPSG:4326' WHERE key = 'projectedCoordSystem'")
    crs = query(map_path, "SELECT value FROM meta WHERE key = 'projectedCoordSystem'")[0][0]
    with pytest.raises(ValueError) as err:
        read_map(gpkg, LANE_POINTS, CROSSWALK_POINTS, "x")
    assert str(err.value).startswith(f"{gpkg}: layer 'lanes_polygons' is in {crs}, not the map's "
                                     "projected CRS EPSG:4326")


def test_expected_errors_are_one_line(log_db, tmp_path):
    db = changed_copy(log_db, tmp_path, "DROP TABLE scene", "DROP TABLE category")
    with pytest.raises(ValueError) as err:
        read_log(db, "mini", RATE_HZ, 1)
    assert "\n" not in str(err.value) and str(err.value).startswith(str(db))
    assert "missing table scene" in str(err.value) and "missing table category" in str(err.value)


# ---------------------------------------------------------------------------------------------- maps


def geometry(blob: bytes) -> shapely.Geometry:
    """A GeoPackage geometry blob: 8-byte header, an envelope sized by flags bits 1-3, then WKB."""
    envelope = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}[(blob[3] >> 1) & 7]
    return shapely.from_wkb(bytes(blob[8 + envelope:]))


def line(blob: bytes, points: int) -> np.ndarray:
    return resample_polyline(shapely.get_coordinates(geometry(blob)), points)


def test_map_lanes_and_connectors(map_path):
    rec = read_map(map_path, LANE_POINTS, CROSSWALK_POINTS, "m")
    lanes = query(map_path, "SELECT 'lane_' || l.fid, 0, bp.geom, lb.geom, rb.geom FROM lanes_polygons l "
                            "JOIN baseline_paths bp ON bp.lane_fid = l.fid "
                            "JOIN boundaries lb ON lb.fid = l.left_boundary_fid "
                            "JOIN boundaries rb ON rb.fid = l.right_boundary_fid")
    connectors = query(map_path, "SELECT 'connector_' || c.fid, "
                                 "coalesce(c.traffic_light_stop_line_fids, '') != '', "
                                 "bp.geom, lb.geom, rb.geom FROM lane_connectors c "
                                 "JOIN baseline_paths bp ON bp.lane_connector_fid = c.fid "
                                 f"JOIN {WIDTHS} w ON w.lane_connector_fid = c.fid "
                                 "JOIN boundaries lb ON lb.fid = w.left_boundary_fid "
                                 "JOIN boundaries rb ON rb.fid = w.right_boundary_fid")
    want = {row[0]: row for row in lanes + connectors}
    assert len(want) == len(lanes) + len(connectors) == len(rec.lane_id) == len(set(rec.lane_id.tolist()))
    for i, ident in enumerate(rec.lane_id.tolist()):
        _, has_light, centre, left, right = want[ident]
        assert rec.lane_has_light[i] == bool(has_light)
        np.testing.assert_allclose(rec.lane_center[i], line(centre, LANE_POINTS), rtol=0, atol=1e-9)
        np.testing.assert_allclose(rec.lane_left[i], line(left, LANE_POINTS), rtol=0, atol=1e-9)
        np.testing.assert_allclose(rec.lane_right[i], line(right, LANE_POINTS), rtol=0, atol=1e-9)
    assert 0 < rec.lane_has_light.sum() == sum(1 for c in connectors if c[1])
    heading = rec.lane_center[:, -1] - rec.lane_center[:, 0]
    to_left = rec.lane_left.mean(axis=1) - rec.lane_center.mean(axis=1)
    assert np.all(cross(heading, to_left) > 0)  # left is left of the driving direction


def test_map_crosswalks(map_path):
    rec = read_map(map_path, LANE_POINTS, CROSSWALK_POINTS, "m")
    rows = dict(query(map_path, "SELECT 'crosswalk_' || fid, geom FROM crosswalks"))
    assert sorted(rec.crosswalk_id.tolist()) == sorted(rows) and rec.crosswalk_points.shape[1:] == (13, 2)
    for ident, points in zip(rec.crosswalk_id.tolist(), rec.crosswalk_points, strict=True):
        ring = geometry(rows[ident]).exterior
        assert shapely.distance(ring, shapely.points(points)).max() < 1e-6
        np.testing.assert_array_equal(points[0], points[-1])  # closed ring


def rewrite_layer(src: Path, dst_dir: Path, layer: str, edit) -> Path:
    """A copy of a map with one layer rewritten (fids kept) after ``edit(geometries, columns)`` changed it.

    Plain sqlite3 cannot UPDATE a geometry table (its R-tree triggers need GDAL's SQL functions).
    """
    gpkg = dst_dir / "map.gpkg"
    shutil.copyfile(src, gpkg)
    meta, fids, geoms, values = pyogrio.raw.read(gpkg, layer=layer, return_fids=True)
    columns = {"fid": fids, **dict(zip(meta["fields"], values, strict=True))}
    geoms = shapely.from_wkb(geoms)
    edit(geoms, columns)
    pyogrio.raw.write(gpkg, np.array(shapely.to_wkb(geoms), dtype=object), list(columns.values()),
                      list(columns), layer=layer, driver="GPKG", geometry_type=meta["geometry_type"],
                      crs=meta["crs"], layer_options={"OVERWRITE": "YES"})
    assert pyogrio.raw.read(gpkg, layer=layer, return_fids=True)[1].tolist() == fids.tolist()
    return gpkg


def test_boundaries_drawn_backwards_are_aligned(map_path, tmp_path):
    def reverse_some(geoms, columns):
        geoms[::2] = shapely.reverse(geoms[::2])

    gpkg = rewrite_layer(map_path, tmp_path, "boundaries", reverse_some)
    rec, original = (read_map(p, LANE_POINTS, CROSSWALK_POINTS, "m") for p in (gpkg, map_path))
    assert rec.meta["offset_boundary_sides"] == 0
    np.testing.assert_allclose(rec.lane_left, original.lane_left, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec.lane_right, original.lane_right, rtol=0, atol=1e-9)


def test_connectors_without_stop_lines_have_no_light(map_path, tmp_path):
    unlit = "SELECT fid FROM lane_connectors WHERE coalesce(traffic_light_stop_line_fids, '') = ''"
    before = {fid for (fid,) in query(map_path, unlit)}  # the joins between a road's lane groups

    def clear_two(geoms, columns):
        lit = [i for i, fid in enumerate(columns["fid"].tolist()) if fid not in before]
        columns["traffic_light_stop_line_fids"][lit[:2]] = ["", None]

    gpkg = rewrite_layer(map_path, tmp_path, "lane_connectors", clear_two)
    fids = [fid for (fid,) in query(gpkg, unlit)]
    assert len(fids) == len(before) + 2
    rec = read_map(gpkg, LANE_POINTS, CROSSWALK_POINTS, "m")
    lit = dict(zip(rec.lane_id.tolist(), rec.lane_has_light.tolist(), strict=True))
    assert [name for name, on in lit.items() if name.startswith("connector_") and not on] == [
        f"connector_{fid}" for fid in fids]


def test_connector_boundaries_fall_back_to_offsets(map_path, tmp_path):
    def drop_boundary_fids(geoms, columns):
        del columns["left_boundary_fid"], columns["right_boundary_fid"]

    gpkg = rewrite_layer(map_path, tmp_path, WIDTHS, drop_boundary_fids)
    assert list(pyogrio.read_info(gpkg, layer=WIDTHS)["fields"]) == ["lane_connector_fid"]
    rec = read_map(gpkg, LANE_POINTS, CROSSWALK_POINTS, "m")
    connectors = np.array([i.startswith("connector_") for i in rec.lane_id.tolist()])
    assert rec.meta["offset_boundary_sides"] == 2 * connectors.sum() > 0
    rows = query(gpkg, f"SELECT w.lane_connector_fid, w.geom, bp.geom FROM {WIDTHS} w "
                       "JOIN baseline_paths bp ON bp.lane_connector_fid = w.lane_connector_fid")
    width = {f"connector_{fid}": geometry(polygon).area / geometry(base).length
             for fid, polygon, base in rows}
    for i in np.flatnonzero(connectors):
        centre = shapely.LineString(rec.lane_center[i])
        for side in (rec.lane_left[i], rec.lane_right[i]):
            offsets = shapely.distance(centre, shapely.points(side))
            assert abs(np.median(offsets) - width[rec.lane_id[i]] / 2) < 0.05
        heading = rec.lane_center[i, -1] - rec.lane_center[i, 0]
        assert cross(heading, rec.lane_left[i].mean(0) - rec.lane_right[i].mean(0)) > 0
    original = read_map(map_path, LANE_POINTS, CROSSWALK_POINTS, "m")
    np.testing.assert_array_equal(rec.lane_left[~connectors], original.lane_left[~connectors])


def test_drivable_area_holds_the_ego(read, map_path):
    layers = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")
    polygons = [geometry(g) for name in layers for (g,) in query(map_path, f"SELECT geom FROM {name}")]
    area = drivable_area(map_path)
    assert area.area == pytest.approx(shapely.union_all(polygons).area, rel=1e-9)
    ego = np.concatenate([r.ego_xy for r in read[0]])
    assert shapely.contains_xy(area, ego[:, 0], ego[:, 1]).all()  # poses and map share the projected frame

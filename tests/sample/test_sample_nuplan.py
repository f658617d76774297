"""The nuPlan sample: log databases and maps in the release format, and faithful to the simulated city.

Expected schemas, map facts and devkit SQL are written out here (not imported from the writer or schema
module) so a drift in either shows up; simulated values are recomputed from ``sample_city``.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import pytest
import shapely

from pipelines.sample.city import AgentKind, Signal, SimulatedCity
from pipelines.sample.nuplan_log_writer import write_nuplan
from pipelines.sample.nuplan_map_writer import JOIN_PREFIX, nuplan_road_map
from pipelines.sample.scenes import Span, cut_spans

MAPS = {  # name: (version, EPSG, where the city origin sits in that UTM zone)
    "sg-one-north": ("9.17.1964", 32648, (365000.0, 143000.0)),
    "us-ma-boston": ("9.12.1817", 32619, (332000.0, 4690000.0)),
    "us-nv-las-vegas-strip": ("9.15.1915", 32611, (664000.0, 3997000.0)),
    "us-pa-pittsburgh-hazelwood": ("9.17.1937", 32617, (586000.0, 4477000.0)),
}
F, B, INT, V64, V128, T = "FLOAT", "BLOB", "INTEGER", "VARCHAR(64)", "VARCHAR(128)", "TEXT"
COLUMNS = {  # the devkit's tables, columns in order with their declared types
    "log": [
        ("token", B),
        ("vehicle_name", V64),
        ("date", V64),
        ("timestamp", INT),
        ("logfile", V64),
        ("location", V64),
        ("map_version", V64),
    ],
    "ego_pose": [
        ("token", B),
        ("timestamp", INT),
        ("x", F),
        ("y", F),
        ("z", F),
        ("qw", F),
        ("qx", F),
        ("qy", F),
        ("qz", F),
        ("vx", F),
        ("vy", F),
        ("vz", F),
        ("acceleration_x", F),
        ("acceleration_y", F),
        ("acceleration_z", F),
        ("angular_rate_x", F),
        ("angular_rate_y", F),
        ("angular_rate_z", F),
        ("epsg", INT),
        ("log_token", B),
    ],
    "camera": [
        ("token", B),
        ("log_token", B),
        ("channel", V64),
        ("model", V64),
        ("translation", B),
        ("rotation", B),
        ("intrinsic", B),
        ("distortion", B),
        ("width", INT),
        ("height", INT),
    ],
    "image": [
        ("token", B),
        ("next_token", B),
        ("prev_token", B),
        ("ego_pose_token", B),
        ("camera_token", B),
        ("filename_jpg", V128),
        ("timestamp", INT),
    ],
    "lidar": [
        ("token", B),
        ("log_token", B),
        ("channel", V64),
        ("model", V64),
        ("translation", B),
        ("rotation", B),
    ],
    "lidar_pc": [
        ("token", B),
        ("next_token", B),
        ("prev_token", B),
        ("ego_pose_token", B),
        ("lidar_token", B),
        ("scene_token", B),
        ("filename", V128),
        ("timestamp", INT),
    ],
    "lidar_box": [
        ("token", B),
        ("lidar_pc_token", B),
        ("track_token", B),
        ("next_token", B),
        ("prev_token", B),
        ("x", F),
        ("y", F),
        ("z", F),
        ("width", F),
        ("length", F),
        ("height", F),
        ("vx", F),
        ("vy", F),
        ("vz", F),
        ("yaw", F),
        ("confidence", F),
    ],
    "track": [("token", B), ("category_token", B), ("width", F), ("length", F), ("height", F)],
    "category": [("token", B), ("name", V64), ("description", T)],
    "scene": [("token", B), ("log_token", B), ("name", T), ("goal_ego_pose_token", B), ("roadblock_ids", T)],
    "scenario_tag": [("token", B), ("lidar_pc_token", B), ("type", T), ("agent_track_token", B)],
    "traffic_light_status": [
        ("token", B),
        ("lidar_pc_token", B),
        ("lane_connector_id", INT),
        ("status", "VARCHAR(8)"),
    ],
}
REFERENCES = [  # (table, token column, referenced table); NULL allowed only in the chain columns
    ("ego_pose", "log_token", "log"),
    ("camera", "log_token", "log"),
    ("lidar", "log_token", "log"),
    ("image", "ego_pose_token", "ego_pose"),
    ("image", "camera_token", "camera"),
    ("lidar_pc", "ego_pose_token", "ego_pose"),
    ("lidar_pc", "lidar_token", "lidar"),
    ("lidar_pc", "scene_token", "scene"),
    ("lidar_box", "lidar_pc_token", "lidar_pc"),
    ("lidar_box", "track_token", "track"),
    ("track", "category_token", "category"),
    ("scene", "log_token", "log"),
    ("scene", "goal_ego_pose_token", "ego_pose"),
    ("scenario_tag", "lidar_pc_token", "lidar_pc"),
    ("traffic_light_status", "lidar_pc_token", "lidar_pc"),
]
LAYER_COLUMNS = {
    "baseline_paths": {"lane_fid", "lane_connector_fid"},
    "boundaries": set(),
    "carpark_areas": set(),
    "crosswalks": set(),
    "dubins_nodes": set(),
    "gen_lane_connectors_scaled_width_polygons": {
        "lane_connector_fid",
        "left_boundary_fid",
        "right_boundary_fid",
    },
    "generic_drivable_areas": set(),
    "intersections": set(),
    "lane_connectors": {
        "exit_lane_fid",
        "entry_lane_fid",
        "lane_group_connector_fid",
        "speed_limit_mps",
        "traffic_light_stop_line_fids",
    },
    "lane_group_connectors": {"from_lane_group_fid", "to_lane_group_fid", "intersection_fid"},
    "lane_groups_polygons": set(),
    "lanes_polygons": {
        "lane_fid",
        "lane_group_fid",
        "lane_index",
        "left_boundary_fid",
        "right_boundary_fid",
        "speed_limit_mps",
    },
    "meta": {"key", "value"},
    "road_segments": set(),
    "stop_polygons": {"stop_polygon_type_fid"},
    "traffic_lights": set(),
    "walkways": set(),
}
PACIFICA_REAR_AXLE_TO_CENTER = (4.049 - 1.127) / 2
CATEGORY = {
    AgentKind.CAR: "vehicle",
    AgentKind.VAN: "vehicle",
    AgentKind.TRUCK: "vehicle",
    AgentKind.BUS: "vehicle",
    AgentKind.CYCLIST: "bicycle",
    AgentKind.PEDESTRIAN: "pedestrian",
    AgentKind.UNKNOWN: "generic_object",
}
STATUS = {Signal.GREEN: "green", Signal.YELLOW: "yellow", Signal.RED: "red"}
WORK_ZONE = {"traffic_cone": (0.4, 0.4, 0.7), "barrier": (2.0, 0.45, 1.0), "czone_sign": (0.6, 0.3, 1.8)}  # l, w, h

# Devkit SQL (nuplan/database/nuplan_db/nuplan_scenario_queries.py, v1.2.2), verbatim apart from layout.
DEVKIT_AGENTS = """
    SELECT c.name AS category_name, lb.x, lb.y, lb.z, lb.yaw, lb.width, lb.length, lb.height, lb.vx, lb.vy,
           lb.token, lb.track_token, lp.timestamp
    FROM lidar_box AS lb
    INNER JOIN track AS t ON t.token = lb.track_token
    INNER JOIN category AS c ON c.token = t.category_token
    INNER JOIN lidar_pc AS lp ON lp.token = lb.lidar_pc_token
    WHERE lp.token = ?"""
DEVKIT_EGO = """
    SELECT ep.x, ep.y, ep.qw, ep.qx, ep.qy, ep.qz, lp.timestamp, ep.vx, ep.vy,
           ep.acceleration_x, ep.acceleration_y
    FROM ego_pose AS ep
    INNER JOIN lidar_pc AS lp ON lp.ego_pose_token = ep.token
    WHERE lp.token = ?"""
DEVKIT_TRAFFIC_LIGHTS = """
    SELECT CASE WHEN tl.status == "green" THEN 0 WHEN tl.status == "yellow" THEN 1
                WHEN tl.status == "red" THEN 2 ELSE 3 END AS status,
           tl.lane_connector_id, lp.timestamp AS timestamp
    FROM lidar_pc AS lp
    INNER JOIN traffic_light_status AS tl ON lp.token = tl.lidar_pc_token
    WHERE lp.token = ?"""
DEVKIT_SENSOR_TOKEN = "SELECT token FROM lidar WHERE channel == 'MergedPointCloud';"
# get_scenarios_from_db; {joins} takes its optional valid-mission-goal or camera joins.
DEVKIT_SCENARIOS = """
    WITH ordered_scenes AS (SELECT token, ROW_NUMBER() OVER (ORDER BY name ASC) AS row_num FROM scene),
    num_scenes AS (SELECT COUNT(*) AS cnt FROM scene),
    valid_scenes AS (
        SELECT o.token FROM ordered_scenes AS o CROSS JOIN num_scenes AS n
        WHERE o.row_num >= 3 AND o.row_num < n.cnt - 1
    )
    SELECT lp.token, lp.timestamp, l.map_version AS map_name, MAX(st.type) AS scenario_type
    FROM lidar_pc AS lp
    LEFT OUTER JOIN scenario_tag AS st ON lp.token = st.lidar_pc_token
    INNER JOIN lidar AS ld ON ld.token = lp.lidar_token
    INNER JOIN log AS l ON ld.log_token = l.token
    INNER JOIN valid_scenes AS vs ON lp.scene_token = vs.token
    {joins}
    GROUP BY lp.token, lp.timestamp, l.map_version
    ORDER BY lp.timestamp ASC;"""
DEVKIT_VALID_GOAL_JOINS = """
    INNER JOIN scene AS invalid_goal_scene ON invalid_goal_scene.token = lp.scene_token
    INNER JOIN ego_pose AS invalid_goal_ego_pose
        ON invalid_goal_scene.goal_ego_pose_token = invalid_goal_ego_pose.token"""
DEVKIT_CAMERA_JOIN = "INNER JOIN image AS img ON img.ego_pose_token = lp.ego_pose_token"


def query(path: Path, sql: str, args: tuple = ()) -> list[sqlite3.Row]:
    connection = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    connection.row_factory = sqlite3.Row
    try:
        return connection.execute(sql, args).fetchall()
    finally:
        connection.close()


@dataclass(frozen=True)
class Log:
    path: Path
    span: Span
    map_name: str

    @property
    def origin(self) -> np.ndarray:
        return np.array(MAPS[self.map_name][2])

    def rows(self, sql: str, args: tuple = ()) -> list[sqlite3.Row]:
        return query(self.path, sql, args)

    def column(self, sql: str) -> np.ndarray:
        return np.array([tuple(row) for row in self.rows(sql)])

    def sim_s(self, timestamps_us: np.ndarray) -> np.ndarray:
        t0 = self.rows("SELECT timestamp FROM log")[0][0]
        return self.span.start_s + (np.asarray(timestamps_us, dtype=np.int64) - t0) * 1e-6


@pytest.fixture(scope="module")
def release(sample_root: Path) -> Path:
    return sample_root / "nuplan"


@pytest.fixture(scope="module")
def logs(release: Path, sample_city: SimulatedCity) -> list[Log]:
    """Every log with the host span it shows: sorted log names follow the order of ``cut_spans``."""
    paths = sorted((release / "nuplan-v1.1" / "splits" / "mini").glob("*.db"))
    assert paths, "no log databases in the sample"
    scenes = len(query(paths[0], "SELECT token FROM scene"))
    spans = cut_spans(sample_city.hosts, len(paths), scenes * 20.0)
    found = []
    for path, span in zip(paths, spans, strict=True):
        map_name = query(path, "SELECT map_version FROM log")[0][0]
        assert path.stem.endswith(f"_{int(span.start_s):05d}_{round(span.end_s):05d}"), path.stem
        found.append(Log(path, span, map_name))
    return found


def map_path(release: Path, name: str) -> Path:
    return release / "maps" / name / MAPS[name][0] / "map.gpkg"


@cache
def read_layer(path: Path, layer: str) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """fids, shapely geometries and fields of one GPKG layer."""
    meta, fids, geometry, fields = pyogrio.raw.read(path, layer=layer, return_fids=True)
    shapes = None if geometry is None else shapely.from_wkb(geometry)
    return fids, shapes, dict(zip(meta["fields"], fields, strict=True))


def city_lane_of_baseline(release: Path, name: str, city: SimulatedCity) -> dict[int, str]:
    """Map lane / connector fid -> lane id of the city as nuPlan holds it (``nuplan_road_map``), matched by
    geometry: the centre line plus the map origin."""
    fids, lines, _ = read_layer(map_path(release, name), "baseline_paths")
    origin = np.array(MAPS[name][2])
    lanes = list(nuplan_road_map(city.road_map).lanes.values())
    ends = np.array([np.concatenate([lane.centerline[0], lane.centerline[-1]]) for lane in lanes])
    matched = {}
    for fid, line in zip(fids, lines, strict=True):
        coords = shapely.get_coordinates(line) - origin
        lane = lanes[int(np.argmin(np.linalg.norm(ends - np.concatenate([coords[0], coords[-1]]), axis=1)))]
        np.testing.assert_allclose(coords, lane.centerline, atol=1e-6)
        matched[int(fid)] = lane.lane_id
    return matched


def wrap(angle: np.ndarray) -> np.ndarray:
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def test_every_table_has_the_devkit_columns_and_types(logs: list[Log]) -> None:
    for log in logs:
        for table, columns in COLUMNS.items():
            info = [(row["name"], row["type"]) for row in log.rows(f"PRAGMA table_info({table})")]
            assert info == columns, (log.path.name, table)
        tables = {row[0] for row in log.rows("SELECT name FROM sqlite_master WHERE type = 'table'")}
        assert tables == set(COLUMNS)


def test_tokens_are_unique_8_byte_blobs_and_references_resolve(logs: list[Log]) -> None:
    for log in logs:
        for table in COLUMNS:
            kinds = log.rows(f"SELECT DISTINCT typeof(token), length(token) FROM {table}")
            assert [tuple(k) for k in kinds] in ([("blob", 8)], []), (log.path.name, table)
            total, distinct = log.rows(f"SELECT COUNT(*), COUNT(DISTINCT token) FROM {table}")[0]
            assert total == distinct, (log.path.name, table)
        for table, column, target in REFERENCES:
            dangling = log.rows(
                f"SELECT COUNT(*) FROM {table} WHERE {column} IS NULL "
                f"OR {column} NOT IN (SELECT token FROM {target})"
            )[0][0]
            assert dangling == 0, (log.path.name, table, column)
        for table in ("lidar_pc", "lidar_box", "image"):
            bad = log.rows(
                f"SELECT COUNT(*) FROM {table} WHERE (next_token IS NOT NULL AND length(next_token) != 8)"
                f" OR (prev_token IS NOT NULL AND length(prev_token) != 8)"
            )[0][0]
            assert bad == 0


def test_timestamps_are_integer_microseconds_of_2021(logs: list[Log]) -> None:
    start, end = 1609459200 * 10**6, 1640995200 * 10**6  # 2021 in unix microseconds
    for log in logs:
        for table in ("log", "ego_pose", "image", "lidar_pc"):
            kinds = {row[0] for row in log.rows(f"SELECT typeof(timestamp) FROM {table}")}
            assert kinds == {"integer"}, (log.path.name, table)
            low, high = log.rows(f"SELECT MIN(timestamp), MAX(timestamp) FROM {table}")[0]
            assert start <= low <= high < end


def test_lidar_clock_is_20hz_with_jitter_and_chained(logs: list[Log]) -> None:
    for log in logs:
        rows = log.rows(
            "SELECT lp.token, lp.next_token, lp.prev_token, lp.timestamp, ep.timestamp AS ego "
            "FROM lidar_pc AS lp JOIN ego_pose AS ep ON ep.token = lp.ego_pose_token "
            "ORDER BY lp.timestamp"
        )
        stamps = np.array([row["timestamp"] for row in rows])
        steps = np.diff(stamps)
        assert abs(np.median(steps) - 50_000) <= 1_000
        assert steps.std() > 50 and steps.min() > 45_000 and steps.max() < 55_000
        ego_lag = stamps - np.array([row["ego"] for row in rows])
        assert np.all(ego_lag != 0) and np.all(np.abs(ego_lag) < 10_000)
        assert rows[0]["prev_token"] is None and rows[-1]["next_token"] is None
        assert all(
            a["next_token"] == b["token"] and b["prev_token"] == a["token"]
            for a, b in zip(rows, rows[1:], strict=False)
        )
        images = np.array([row[0] for row in log.rows("SELECT timestamp FROM image ORDER BY timestamp")])
        assert abs(np.median(np.diff(images)) - 100_000) <= 5_000


def test_scenes_last_20_s_are_ordered_by_name_and_end_at_their_goal(logs: list[Log]) -> None:
    for log in logs:
        scenes = log.rows(
            "SELECT s.name, s.goal_ego_pose_token AS goal, s.roadblock_ids, MIN(lp.timestamp) AS t0,"
            " MAX(lp.timestamp) AS t1 FROM scene AS s "
            "JOIN lidar_pc AS lp ON lp.scene_token = s.token GROUP BY s.token ORDER BY t0"
        )
        assert len(scenes) >= 5
        assert [s["name"] for s in scenes] == sorted(s["name"] for s in scenes)
        for scene in scenes:
            assert 19.9e6 <= scene["t1"] - scene["t0"] <= 20.0e6
            last = log.rows("SELECT ego_pose_token FROM lidar_pc WHERE timestamp = ?", (scene["t1"],))[0][0]
            assert scene["goal"] == last
            assert scene["roadblock_ids"] and all(p.isdigit() for p in scene["roadblock_ids"].split(" "))


def test_roadblock_ids_name_lane_groups_of_the_map(release: Path, logs: list[Log]) -> None:
    for log in logs:
        path = map_path(release, log.map_name)
        roadblocks = {int(f) for f in read_layer(path, "lane_groups_polygons")[0]}
        roadblocks |= {int(f) for f in read_layer(path, "lane_group_connectors")[0]}
        for (ids,) in log.rows("SELECT roadblock_ids FROM scene"):
            assert {int(i) for i in ids.split(" ")} <= roadblocks


def test_devkit_queries_answer(logs: list[Log]) -> None:
    for log in logs:
        assert len(log.rows(DEVKIT_SENSOR_TOKEN)) == 1
        names = sorted(row[0] for row in log.rows("SELECT name FROM scene"))
        sweeps = log.rows(
            "SELECT s.name, lp.ego_pose_token FROM lidar_pc AS lp JOIN scene AS s ON s.token = lp.scene_token"
        )
        imaged = {row[0] for row in log.rows("SELECT ego_pose_token FROM image")}
        valid = [row for row in sweeps if row["name"] in names[2:-2]]
        scenarios = log.rows(DEVKIT_SCENARIOS.format(joins=DEVKIT_VALID_GOAL_JOINS))
        assert len(scenarios) == len(valid) > 0
        assert {row["map_name"] for row in scenarios} == {log.map_name}
        with_cameras = log.rows(DEVKIT_SCENARIOS.format(joins=DEVKIT_CAMERA_JOIN))
        assert len(with_cameras) == sum(row["ego_pose_token"] in imaged for row in valid) > 0
        token = scenarios[len(scenarios) // 2]["token"]
        ego = log.rows(DEVKIT_EGO, (token,))
        assert len(ego) == 1 and ego[0]["timestamp"] == scenarios[len(scenarios) // 2]["timestamp"]
        for row in log.rows(DEVKIT_TRAFFIC_LIGHTS, (token,)):
            assert row["status"] in (0, 1, 2, 3)
        busiest = log.rows(
            "SELECT lidar_pc_token, COUNT(*) FROM lidar_box GROUP BY lidar_pc_token "
            "ORDER BY COUNT(*) DESC, lidar_pc_token LIMIT 1"
        )
        if busiest:
            agents = log.rows(DEVKIT_AGENTS, (busiest[0][0],))
            assert len(agents) == busiest[0][1]
            assert {a["category_name"] for a in agents} <= set(CATEGORY.values()) | set(WORK_ZONE)
    assert any(log.rows("SELECT 1 FROM lidar_box LIMIT 1") for log in logs), "no agent boxes in any log"


def test_ego_pose_is_the_hosts_rear_axle(logs: list[Log], sample_city: SimulatedCity) -> None:
    for log in logs:
        poses = log.column(
            "SELECT timestamp, x, y, qw, qx, qy, qz, vx, epsg FROM ego_pose ORDER BY timestamp"
        )
        q = poses[:, 3:7]
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9) and np.allclose(q[:, 1:3], 0.0)
        assert set(poses[:, 8]) == {MAPS[log.map_name][1]}
        yaw = 2 * np.arctan2(q[:, 3], q[:, 0])
        pos, sim_yaw, vel, _ = sample_city.tracks.sample(log.sim_s(poses[:, 0]))
        host = log.span.agent_index
        centre = (
            poses[:, 1:3]
            - log.origin
            + PACIFICA_REAR_AXLE_TO_CENTER * np.stack([np.cos(yaw), np.sin(yaw)], -1)
        )
        assert np.abs(centre - pos[:, host]).max() < 0.01
        assert np.abs(wrap(yaw - sim_yaw[:, host])).max() < 1e-6
        longitudinal = vel[:, host, 0] * np.cos(yaw) + vel[:, host, 1] * np.sin(yaw)
        assert np.abs(poses[:, 7] - longitudinal).max() < 1e-6


def test_boxes_are_the_agents_near_the_ego(logs: list[Log], sample_city: SimulatedCity) -> None:
    tracks = sample_city.tracks
    for log in logs:
        sweeps = log.rows("SELECT token, timestamp FROM lidar_pc ORDER BY timestamp")
        times = log.sim_s([row["timestamp"] for row in sweeps])
        pos, yaw, vel, present = tracks.sample(times)
        host = log.span.agent_index
        rear = pos[:, host] - PACIFICA_REAR_AXLE_TO_CENTER * np.stack(
            [np.cos(yaw[:, host]), np.sin(yaw[:, host])], -1
        )
        near = present & (np.linalg.norm(pos - rear[:, None], axis=-1) <= 60.0)
        near[:, host] = False
        sweep_of = {row["token"]: i for i, row in enumerate(sweeps)}
        boxes = log.rows(
            "SELECT lb.lidar_pc_token, lb.x, lb.y, lb.yaw, lb.vx, lb.vy, lb.length, c.name "
            "FROM lidar_box AS lb JOIN track AS t ON t.token = lb.track_token "
            "JOIN category AS c ON c.token = t.category_token "
            f"WHERE c.name NOT IN ({', '.join(repr(n) for n in WORK_ZONE)})"  # the writer's road works, below
        )
        assert len(boxes) == near.sum()
        for box in boxes[:: max(1, len(boxes) // 500)]:
            i = sweep_of[box["lidar_pc_token"]]
            gap = np.linalg.norm(pos[i] - (np.array([box["x"], box["y"]]) - log.origin), axis=1)
            agent = int(np.argmin(gap))
            assert gap[agent] < 1e-6 and near[i, agent]
            assert box["name"] == CATEGORY[AgentKind(tracks.kind[agent])]
            assert abs(box["length"] - tracks.extent[agent, 0]) < 1e-6
            assert abs(wrap(box["yaw"] - yaw[i, agent])) < 1e-6 and -np.pi <= box["yaw"] <= np.pi
            assert np.allclose([box["vx"], box["vy"]], vel[i, agent], atol=1e-6)


def test_boxes_are_chained_along_their_track(logs: list[Log]) -> None:
    for log in logs:
        rows = log.rows(
            "SELECT lb.token, lb.track_token, lb.next_token, lb.prev_token FROM lidar_box AS lb "
            "JOIN lidar_pc AS lp ON lp.token = lb.lidar_pc_token ORDER BY lb.track_token, lp.timestamp"
        )
        for a, b in zip(rows, rows[1:], strict=False):
            same = a["track_token"] == b["track_token"]
            assert (a["next_token"] == b["token"]) == same and (b["prev_token"] == a["token"]) == same
        if rows:
            assert rows[0]["prev_token"] is None and rows[-1]["next_token"] is None


def test_traffic_light_status_is_the_simulated_signal(
    release: Path, logs: list[Log], sample_city: SimulatedCity
) -> None:
    checked = 0
    for log in logs:
        lane_of = city_lane_of_baseline(release, log.map_name, sample_city)
        rows = log.rows(
            "SELECT lp.timestamp, tl.lane_connector_id, tl.status FROM traffic_light_status AS tl "
            "JOIN lidar_pc AS lp ON lp.token = tl.lidar_pc_token"
        )
        if not rows:
            continue
        states = sample_city.signal_state_at(log.sim_s([row["timestamp"] for row in rows]))
        for row, state in zip(rows, states, strict=True):
            lane = sample_city.road_map.lanes[lane_of[row["lane_connector_id"]]]
            assert lane.is_connector and lane.signal_id is not None
            assert row["status"] == STATUS[Signal(state[sample_city.signal_ids.index(lane.signal_id)])]
        checked += len(rows)
    assert checked > 0


def test_maps_catalogue_lists_all_four_maps(release: Path) -> None:
    catalogue = json.loads((release / "maps" / "nuplan-maps-v1.0.json").read_text())
    assert set(catalogue) == set(MAPS)
    for name, (version, _, _) in MAPS.items():
        assert catalogue[name]["version"] == version
        assert set(catalogue[name]["layers"]) == set(LAYER_COLUMNS)
        assert map_path(release, name).is_file()


def test_every_map_has_every_layer_in_its_utm_zone(release: Path) -> None:
    for name, (_, epsg, _) in MAPS.items():
        path = map_path(release, name)
        layers = dict(pyogrio.list_layers(path))
        assert set(layers) == set(LAYER_COLUMNS)
        for layer, columns in LAYER_COLUMNS.items():
            info = pyogrio.read_info(path, layer=layer)
            assert info["fid_column"] == "fid" and columns <= set(info["fields"]), (name, layer)
            assert info["crs"] == (None if layer == "meta" else f"EPSG:{epsg}"), (name, layer)
            shapes = read_layer(path, layer)[1]
            if shapes is not None:
                assert shapely.is_valid(shapes).all(), (name, layer)
                declared = shapely.GeometryType[layers[layer].upper()]
                assert set(shapely.get_type_id(shapes).tolist()) <= {declared.value}, (name, layer)
        _, _, meta = read_layer(path, "meta")
        values = dict(zip(meta["key"], meta["value"], strict=True))
        assert values["projectedCoordSystem"] == f"EPSG:{epsg}"


def test_nuplan_view_links_lanes_only_through_connectors(sample_city: SimulatedCity) -> None:
    """Every city link survives, directly or through one join connector whose piece continues the lane; no lane
    links straight to a lane (the devkit's graph alternates lanes and connectors); no geometry is lost."""
    city, view = sample_city.road_map.lanes, nuplan_road_map(sample_city.road_map).lanes
    assert set(city) <= set(view)
    for lane_id, lane in view.items():
        assert all(view[s].is_connector != lane.is_connector for s in lane.successors), lane_id
        assert all(view[p].is_connector != lane.is_connector for p in lane.predecessors), lane_id
    for lane_id, lane in city.items():
        through = set()
        for s in view[lane_id].successors:
            through |= set(view[s].successors) if s.startswith(JOIN_PREFIX) else {s}
        assert through == set(lane.successors), lane_id
        joined = view[lane_id].centerline
        for s in view[lane_id].successors:
            if s.startswith(JOIN_PREFIX):
                np.testing.assert_array_equal(view[s].centerline[0], joined[-1])
                joined = np.concatenate([joined, view[s].centerline[1:]])
        np.testing.assert_array_equal(joined, lane.centerline)


def test_map_lanes_are_the_city_lanes_at_the_map_origin(release: Path, sample_city: SimulatedCity) -> None:
    lanes = nuplan_road_map(sample_city.road_map).lanes
    for name in MAPS:
        path = map_path(release, name)
        lane_of = city_lane_of_baseline(release, name, sample_city)
        assert sorted(lane_of.values()) == sorted(lanes)
        fids, polygons, fields = read_layer(path, "lanes_polygons")
        assert sorted(lane_of[int(f)] for f in fields["lane_fid"]) == sorted(
            k for k, v in lanes.items() if not v.is_connector
        )
        origin = np.array(MAPS[name][2])
        for fid, polygon, index in zip(fids, polygons, fields["lane_index"], strict=True):
            lane = lanes[lane_of[int(fid)]]
            assert index == lane.lane_index
            assert polygon.contains(shapely.Point(lane.centerline[len(lane.centerline) // 2] + origin))
        _, _, connectors = read_layer(path, "lane_connectors")
        conn_fids = read_layer(path, "lane_connectors")[0]
        for fid, exit_fid, entry_fid in zip(
            conn_fids, connectors["exit_lane_fid"], connectors["entry_lane_fid"], strict=True
        ):
            lane = lanes[lane_of[int(fid)]]
            assert lane.is_connector
            assert lane_of[int(exit_fid)] in lane.predecessors and lane_of[int(entry_fid)] in lane.successors


def test_log_poses_lie_on_the_lanes_of_their_map(release: Path, logs: list[Log]) -> None:
    for log in logs:
        _, lines, _ = read_layer(map_path(release, log.map_name), "baseline_paths")
        xy = log.column("SELECT x, y FROM ego_pose")
        points = shapely.points(xy)
        tree = shapely.STRtree(lines)
        nearest = tree.nearest(points)
        assert shapely.distance(points, lines[nearest]).max() < 2.0, log.path.name


def test_logged_ego_stays_in_the_devkit_drivable_area(release: Path, logs: list[Log]) -> None:
    """The devkit's drivable_area_compliance: no footprint corner more than 0.3 m off the drivable layers."""
    for log in logs:
        path = map_path(release, log.map_name)
        layers = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")
        drivable = shapely.union_all(np.concatenate([read_layer(path, layer)[1] for layer in layers]))
        pose = log.column("SELECT x, y, qw, qz FROM ego_pose")
        yaw = 2 * np.arctan2(pose[:, 3], pose[:, 2])
        ahead = np.stack([np.cos(yaw), np.sin(yaw)], -1)
        left = np.stack([-ahead[:, 1], ahead[:, 0]], -1)
        for along in (4.049, -1.127):  # Pacifica front and rear overhang from the rear axle
            for side in (2.297 / 2, -2.297 / 2):
                corners = shapely.points(pose[:, :2] + along * ahead + side * left)
                assert shapely.distance(corners, drivable).max() <= 0.3, log.path.name


def test_logs_span_at_least_two_maps(logs: list[Log]) -> None:
    assert len({log.map_name for log in logs}) >= 2
    for log in logs:
        location = log.rows("SELECT location FROM log")[0][0]
        assert location and log.map_name in MAPS


def test_writing_again_gives_identical_bytes(
    release: Path, logs: list[Log], sample_city: SimulatedCity, tmp_path: Path
) -> None:
    """Rewriting the first two logs (log k depends only on the city and k) gives the same bytes."""
    scenes = len(logs[0].rows("SELECT token FROM scene"))
    write_nuplan(sample_city, tmp_path, 2, scenes)
    again = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    expected = sorted(p.relative_to(release) for p in (release / "maps").rglob("*") if p.is_file())
    expected += [log.path.relative_to(release) for log in logs[:2]]
    assert again == sorted(expected)
    for relative in again:
        assert (release / relative).read_bytes() == (tmp_path / relative).read_bytes(), relative


@pytest.mark.parametrize(("num_logs", "scenes_per_log"), [(0, 5), (2, 4), (100_000, 5)])
def test_bad_sizes_raise_value_error(
    sample_city: SimulatedCity, tmp_path: Path, num_logs: int, scenes_per_log: int
) -> None:
    with pytest.raises(ValueError):
        write_nuplan(sample_city, tmp_path, num_logs, scenes_per_log)
    assert not any(tmp_path.iterdir())


def oriented_boxes(xy: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Shapely boxes of centres, headings and sizes."""
    ahead = np.stack([np.cos(yaw), np.sin(yaw)], -1)[:, None]
    left = np.stack([-np.sin(yaw), np.cos(yaw)], -1)[:, None]
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])[None]
    corners = (xy[:, None] + signs[..., :1] * (np.asarray(length)[:, None, None] / 2) * ahead
               + signs[..., 1:] * (np.asarray(width)[:, None, None] / 2) * left)
    return shapely.polygons(corners)


def test_some_logs_pass_road_works_on_the_verge(release: Path, logs: list[Log], sample_city: SimulatedCity) -> None:
    """Logs 0, 2, ... hold a road-works site (a czone sign, cones, a barrier) near their route: static boxes of the
    devkit's static categories with their sizes, off every lane and connector of the map, never touching any agent
    of the city at any sweep; the other logs hold none."""
    tracks = sample_city.tracks
    for k, log in enumerate(logs):
        rows = log.rows(
            "SELECT t.token, c.name, lb.x, lb.y, lb.yaw, lb.length, lb.width, lb.height, lb.vx, lb.vy, lp.timestamp "
            "FROM lidar_box AS lb JOIN track AS t ON t.token = lb.track_token "
            "JOIN category AS c ON c.token = t.category_token JOIN lidar_pc AS lp ON lp.token = lb.lidar_pc_token "
            f"WHERE c.name IN ({', '.join(repr(n) for n in WORK_ZONE)}) ORDER BY lp.timestamp"
        )
        if k % 2:
            assert rows == [], log.path.name
            continue
        names = {row["name"] for row in rows}
        assert names == set(WORK_ZONE), log.path.name
        objects: dict[bytes, set] = {}
        for row in rows:
            objects.setdefault(row["token"], set()).add((row["name"], row["x"], row["y"], row["yaw"]))
            assert (row["length"], row["width"], row["height"]) == WORK_ZONE[row["name"]]
            assert row["vx"] == row["vy"] == 0.0
        assert all(len(seen) == 1 for seen in objects.values())  # static: one pose per track
        assert 3 <= len(objects) <= 7
        poses = np.array([next(iter(seen))[1:] for seen in objects.values()]) - [*log.origin, 0.0]
        sizes = np.array([WORK_ZONE[next(iter(seen))[0]] for seen in objects.values()])
        zone = oriented_boxes(poses[:, :2], poses[:, 2], sizes[:, 0], sizes[:, 1])
        path = map_path(release, log.map_name)
        lanes = np.concatenate([read_layer(path, layer)[1] for layer in
                                ("lanes_polygons", "gen_lane_connectors_scaled_width_polygons")])
        lanes = shapely.transform(lanes, lambda xy, origin=log.origin: xy - origin)
        assert not shapely.intersects(zone[:, None], lanes[None]).any()  # on the verge, off the carriageway
        pos, yaw, _, present = tracks.sample(log.sim_s([row[0] for row in log.rows("SELECT timestamp FROM "
                                                                                    "lidar_pc")]))
        for i in range(0, len(pos), 10):  # every 0.5 s
            seen = np.flatnonzero(present[i])
            agents = oriented_boxes(pos[i, seen], yaw[i, seen], tracks.extent[seen, 0], tracks.extent[seen, 1])
            assert not shapely.intersects(zone[:, None], agents[None]).any(), (log.path.name, i)


def test_some_speed_limits_are_unmapped(release: Path, sample_city: SimulatedCity) -> None:
    """speed_limit_mps is NULL for every lane and connector of some roadblocks (as the release leaves some unmapped);
    the others carry their city lane's limit."""
    lanes = nuplan_road_map(sample_city.road_map).lanes
    for name in MAPS:
        lane_of = city_lane_of_baseline(release, name, sample_city)
        nulls, total = 0, 0
        for layer, group in (("lanes_polygons", "lane_group_fid"), ("lane_connectors", "lane_group_connector_fid")):
            fids, _, fields = read_layer(map_path(release, name), layer)
            by_group: dict[int, set[bool]] = {}
            for fid, limit, roadblock in zip(fids, fields["speed_limit_mps"], fields[group], strict=True):
                unmapped = limit is None or np.isnan(limit)
                by_group.setdefault(int(roadblock), set()).add(unmapped)
                if not unmapped:
                    assert limit == lanes[lane_of[int(fid)]].speed_limit_mps
                nulls, total = nulls + unmapped, total + 1
            assert all(len(v) == 1 for v in by_group.values())  # a roadblock is mapped or not, whole
        assert 0 < nulls < total / 2, name

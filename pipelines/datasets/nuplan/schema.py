"""The nuPlan release format (devkit v1.2.2): log-database tables, categories, maps and map layers.

Shared by the sample writer and the reader so both agree on one definition. Column order, declared SQLite
types and nullability follow the devkit's own schema (its ORM models and the minimal-DB builder its SQL tests
use): tokens are 8-byte BLOBs, timestamps INTEGER microseconds, floats FLOAT (REAL affinity), and the camera
and lidar extrinsics/intrinsics are pickled Python lists in BLOBs.
"""

from __future__ import annotations

from dataclasses import dataclass

Column = tuple[str, str, bool]  # name, declared SQLite type, NOT NULL


def _floats(*names: str) -> tuple[Column, ...]:
    return tuple((name, "FLOAT", False) for name in names)


TABLES: dict[str, tuple[Column, ...]] = {
    "log": (
        ("token", "BLOB", True),
        ("vehicle_name", "VARCHAR(64)", False),
        ("date", "VARCHAR(64)", False),
        ("timestamp", "INTEGER", False),
        ("logfile", "VARCHAR(64)", False),
        ("location", "VARCHAR(64)", False),
        ("map_version", "VARCHAR(64)", False),
    ),
    "ego_pose": (
        ("token", "BLOB", True),
        ("timestamp", "INTEGER", False),
        *_floats(
            "x",
            "y",
            "z",
            "qw",
            "qx",
            "qy",
            "qz",
            "vx",
            "vy",
            "vz",
            "acceleration_x",
            "acceleration_y",
            "acceleration_z",
            "angular_rate_x",
            "angular_rate_y",
            "angular_rate_z",
        ),
        ("epsg", "INTEGER", False),
        ("log_token", "BLOB", True),
    ),
    "camera": (
        ("token", "BLOB", True),
        ("log_token", "BLOB", True),
        ("channel", "VARCHAR(64)", False),
        ("model", "VARCHAR(64)", False),
        ("translation", "BLOB", False),
        ("rotation", "BLOB", False),
        ("intrinsic", "BLOB", False),
        ("distortion", "BLOB", False),
        ("width", "INTEGER", False),
        ("height", "INTEGER", False),
    ),
    "image": (
        ("token", "BLOB", True),
        ("next_token", "BLOB", False),
        ("prev_token", "BLOB", False),
        ("ego_pose_token", "BLOB", True),
        ("camera_token", "BLOB", True),
        ("filename_jpg", "VARCHAR(128)", False),
        ("timestamp", "INTEGER", False),
    ),
    "lidar": (
        ("token", "BLOB", True),
        ("log_token", "BLOB", True),
        ("channel", "VARCHAR(64)", False),
        ("model", "VARCHAR(64)", False),
        ("translation", "BLOB", False),
        ("rotation", "BLOB", False),
    ),
    "lidar_pc": (
        ("token", "BLOB", True),
        ("next_token", "BLOB", False),
        ("prev_token", "BLOB", False),
        ("ego_pose_token", "BLOB", True),
        ("lidar_token", "BLOB", True),
        ("scene_token", "BLOB", False),
        ("filename", "VARCHAR(128)", False),
        ("timestamp", "INTEGER", False),
    ),
    "lidar_box": (
        ("token", "BLOB", True),
        ("lidar_pc_token", "BLOB", True),
        ("track_token", "BLOB", True),
        ("next_token", "BLOB", False),
        ("prev_token", "BLOB", False),
        *_floats("x", "y", "z", "width", "length", "height", "vx", "vy", "vz", "yaw", "confidence"),
    ),
    "track": (
        ("token", "BLOB", True),
        ("category_token", "BLOB", True),
        *_floats("width", "length", "height"),
    ),
    "category": (
        ("token", "BLOB", True),
        ("name", "VARCHAR(64)", False),
        ("description", "TEXT", False),
    ),
    "scene": (
        ("token", "BLOB", True),
        ("log_token", "BLOB", True),
        ("name", "TEXT", False),
        ("goal_ego_pose_token", "BLOB", False),
        ("roadblock_ids", "TEXT", False),
    ),
    "scenario_tag": (
        ("token", "BLOB", True),
        ("lidar_pc_token", "BLOB", True),
        ("type", "TEXT", False),
        ("agent_track_token", "BLOB", False),
    ),
    "traffic_light_status": (
        ("token", "BLOB", True),
        ("lidar_pc_token", "BLOB", True),
        ("lane_connector_id", "INTEGER", False),
        ("status", "VARCHAR(8)", False),
    ),
}


def create_table_sql(table: str) -> str:
    """The CREATE TABLE statement of one log table, primary key on ``token`` as in the release."""
    columns = [
        f"{name} {sql_type}{' NOT NULL' if not_null else ''}" for name, sql_type, not_null in TABLES[table]
    ]
    return f"CREATE TABLE {table} ({', '.join(columns)}, PRIMARY KEY (token))"


# Taxonomy of the category table; the first three are agents, the rest static objects.
CATEGORIES: tuple[str, ...] = (
    "vehicle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
    "barrier",
    "czone_sign",
    "generic_object",
)
TRAFFIC_LIGHT_STATUSES: tuple[str, ...] = ("green", "yellow", "red", "unknown")
LIDAR_CHANNEL = "MergedPointCloud"  # the devkit's scenario queries look the lidar up by this channel
LIDAR_HZ = 20.0  # lidar_pc is the clock of a log
SCENE_MAX_S = 20.0
MIN_SCENES_PER_LOG = 5  # the scenario query keeps only scenes with two scenes before and two after

# Chrysler Pacifica (the ego): ego_pose is the rear axle; the box centre is REAR_AXLE_TO_CENTER ahead of it.
PACIFICA_WIDTH = 2.297
PACIFICA_FRONT_LENGTH = 4.049  # rear axle to front bumper
PACIFICA_REAR_LENGTH = 1.127  # rear axle to rear bumper
PACIFICA_WHEEL_BASE = 3.089
REAR_AXLE_TO_CENTER = (PACIFICA_FRONT_LENGTH - PACIFICA_REAR_LENGTH) / 2


@dataclass(frozen=True)
class MapSpec:
    """One of the four released maps; logs name it in ``log.map_version`` and carry its ``epsg``."""

    name: str
    version: str
    epsg: int
    location: str  # log.location

    @property
    def crs(self) -> str:
        """The CRS string of the layers and of the meta row the devkit passes to ``to_crs``."""
        return f"EPSG:{self.epsg}"


MAPS: dict[str, MapSpec] = {
    spec.name: spec
    for spec in (
        MapSpec("sg-one-north", "9.17.1964", 32648, "singapore"),
        MapSpec("us-ma-boston", "9.12.1817", 32619, "boston"),
        MapSpec("us-nv-las-vegas-strip", "9.15.1915", 32611, "las_vegas"),
        MapSpec("us-pa-pittsburgh-hazelwood", "9.17.1937", 32617, "pittsburgh"),
    )
}
MAPS_JSON = "nuplan-maps-v1.0.json"
META_LAYER = "meta"
PROJECTED_CRS_KEY = "projectedCoordSystem"

# Every vector layer of map.gpkg with its geometry type and the columns readers rely on (fid is the GPKG fid).
MAP_LAYERS: dict[str, tuple[str | None, tuple[str, ...]]] = {
    "baseline_paths": ("LineString", ("fid", "lane_fid", "lane_connector_fid")),
    "boundaries": ("LineString", ("fid",)),
    "carpark_areas": ("Polygon", ("fid",)),
    "crosswalks": ("Polygon", ("fid",)),
    "dubins_nodes": ("Point", ("fid",)),
    "generic_drivable_areas": ("Polygon", ("fid",)),
    "gen_lane_connectors_scaled_width_polygons": (
        "Polygon",
        ("fid", "lane_connector_fid", "left_boundary_fid", "right_boundary_fid"),
    ),
    "intersections": ("Polygon", ("fid",)),
    "lane_connectors": (
        "LineString",
        (
            "fid",
            "exit_lane_fid",
            "entry_lane_fid",
            "lane_group_connector_fid",
            "speed_limit_mps",
            "traffic_light_stop_line_fids",
            "intersection_fid",
        ),
    ),
    "lane_group_connectors": (
        "Polygon",
        ("fid", "from_lane_group_fid", "to_lane_group_fid", "intersection_fid"),
    ),
    "lane_groups_polygons": ("Polygon", ("fid",)),
    "lanes_polygons": (
        "Polygon",
        (
            "fid",
            "lane_fid",
            "lane_group_fid",
            "lane_index",
            "left_boundary_fid",
            "right_boundary_fid",
            "speed_limit_mps",
        ),
    ),
    META_LAYER: (None, ("key", "value")),
    "road_segments": ("Polygon", ("fid",)),
    "stop_polygons": ("Polygon", ("fid", "stop_polygon_type_fid")),
    "traffic_lights": ("Point", ("fid",)),
    "walkways": ("Polygon", ("fid",)),
}
STOP_POLYGON_TRAFFIC_LIGHT = 2  # devkit StopLineType.TRAFFIC_LIGHT

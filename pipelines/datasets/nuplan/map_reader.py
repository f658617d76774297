"""Read a nuPlan ``map.gpkg`` into a ``MapRecord`` (lanes, lane connectors, crosswalks) and its drivable area.

Layers are read with pyogrio as the devkit does (the GPKG fid is the object id). Geometry stays in the map's
projected CRS, the one the ``meta`` layer names and the logs' poses use. There is no pyproj here, so a layer
stored in another CRS is refused with a ValueError instead of being reprojected: frames never mix silently.

Choices (the devkit's where it has one):
- lane ids are ``lane_<lanes_polygons fid>`` and ``connector_<lane_connectors fid>``: lanes and connectors are
  separate tables in the release, so their fids may collide; the prefixes keep ids unique. ``read_log`` uses
  ``connector_id`` for ``traffic_light_status.lane_connector_id``, so light rows join these lanes.
- the centre line is the lane's baseline path (``baseline_paths.lane_fid`` / ``lane_connector_fid``); a lane
  or connector without one is dropped (counted in ``meta``).
- lane boundaries come from ``boundaries`` via ``lanes_polygons.left/right_boundary_fid``; connector
  boundaries via ``gen_lane_connectors_scaled_width_polygons.left/right_boundary_fid`` (as the devkit's lane
  connector does). Where a boundary fid is absent or dangling, the baseline is offset by half the width of the
  object's polygon (area / baseline length), or by half ``DEFAULT_LANE_WIDTH_M`` without a polygon; ``meta``
  counts the offset sides. Boundaries are reversed when drawn against the baseline's direction.
- ``lane_has_light``: connectors with a non-empty ``traffic_light_stop_line_fids`` (the devkit's
  ``has_traffic_lights``); a map is read once, not per log, so status rows do not enter it. Lanes: False.
- crosswalks: the polygon's exterior ring, closed, resampled to ``crosswalk_points``; ids ``crosswalk_<fid>``.
- what nuPlan's metrics need, per kept lane (the devkit's map API: ``NuPlanLane`` / ``NuPlanLaneConnector``): the
  speed limit, ``speed_limit_mps`` of ``lanes_polygons`` / ``lane_connectors`` (NULL or a missing column: NaN, and
  one warning line in ``meta["warnings"]``); the polygon as the release stores it, the ``lanes_polygons`` geometry
  of a lane and the ``gen_lane_connectors_scaled_width_polygons`` geometry of a connector (None without one), not
  rebuilt from the boundaries; the roadblock id, ``lane_group_fid`` of a lane and ``lane_group_connector_fid`` of a
  connector, as a string (the devkit's ``get_roadblock_id``; None where NULL). The ``intersections`` layer's
  polygons, ids ``intersection_<fid>``.
- the lane graph (the devkit's edges): a connector's predecessor is its ``exit_lane_fid`` lane (the lane it leaves)
  and its successor its ``entry_lane_fid`` lane; a lane's successors are the connectors leaving it, its
  predecessors those entering it. Left / right: the lanes of the same ``lane_group_fid`` whose ``lane_index`` is
  one less / one more (the map numbers lanes from the left); connectors have none. Links to lanes or connectors
  not in the record are dropped and counted (``pipelines.lane_graph.attach_links``).
- ``meta["references"]``: per kind, the fids the reader looks up and how many name no row of their layer
  (``_references``); the driver records them and fails or warns (docs/failure-modes.md).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyogrio.errors
import pyogrio.raw
import shapely

from core.scene import MapRecord, resample_polyline
from pipelines.datasets.nuplan.schema import MAPS_JSON, META_LAYER, PROJECTED_CRS_KEY
from pipelines.lane_graph import attach_links

SPEED_LIMIT = "speed_limit_mps"  # lanes_polygons and lane_connectors (the devkit's NuPlanLane.speed_limit_mps)
DEFAULT_LANE_WIDTH_M = 3.7  # a US lane (12 ft): only when an object has neither boundary nor polygon
DRIVABLE_LAYERS = ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas")


def lane_id(fid: int) -> str:
    return f"lane_{fid}"


def connector_id(fid: int) -> str:
    return f"connector_{fid}"


def resolve_map(maps_root: Path, map_name: str) -> Path:
    """``<maps_root>/<map_name>/<version>/map.gpkg`` with the version from ``nuplan-maps-v1.0.json``."""
    catalogue = Path(maps_root) / MAPS_JSON
    try:
        versions = json.loads(catalogue.read_text())
    except OSError as err:
        raise ValueError(f"{catalogue}: cannot read the maps catalogue ({err.strerror})") from None
    except ValueError:
        raise ValueError(f"{catalogue}: the maps catalogue is not JSON") from None
    entry = versions.get(map_name) if isinstance(versions, dict) else None
    version = entry.get("version") if isinstance(entry, dict) else None
    if not isinstance(version, str):
        raise ValueError(f"{catalogue}: no version for map '{map_name}'")
    path = Path(maps_root) / map_name / version / "map.gpkg"
    if not path.is_file():
        raise ValueError(f"{path}: map file not found (map '{map_name}', version {version})")
    return path


@dataclass(frozen=True)
class _Layer:
    fid: np.ndarray  # (n,) int64
    geometry: np.ndarray  # (n,) shapely geometries (None where a row has none)
    columns: dict[str, np.ndarray]


class _GeoPackage:
    """An opened map: its path and the projected CRS every layer must be in."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise ValueError(f"{self.path}: map file not found")
        meta = self.layer(META_LAYER, ("key", "value"), geometry=False)
        pairs = zip(meta.columns["key"], meta.columns["value"], strict=True)
        crs = [v for k, v in pairs if k == PROJECTED_CRS_KEY]
        if not crs or not isinstance(crs[0], str):
            raise ValueError(f"{self.path}: layer '{META_LAYER}' has no '{PROJECTED_CRS_KEY}' row")
        self.crs = crs[0]

    def layer(self, name: str, required: tuple[str, ...] = (), optional: tuple[str, ...] = (),
              geometry: bool = True) -> _Layer:
        """One layer's fids, geometries and columns; refuses missing columns and a foreign CRS."""
        try:
            meta, fid, wkb, values = pyogrio.raw.read(self.path, layer=name, read_geometry=geometry,
                                                      return_fids=True)
        except pyogrio.errors.DataSourceError as err:
            raise ValueError(f"{self.path}: not a readable GeoPackage ({err})") from None
        except pyogrio.errors.DataLayerError:
            raise ValueError(f"{self.path}: no layer '{name}'") from None
        fields = list(meta["fields"])
        missing = [c for c in required if c not in fields]
        if missing:
            raise ValueError(f"{self.path}: layer '{name}' lacks column(s) {', '.join(missing)}")
        if geometry and _crs_key(meta["crs"]) != _crs_key(self.crs):
            raise ValueError(f"{self.path}: layer '{name}' is in {meta['crs']}, not the map's projected CRS "
                             f"{self.crs}; reproject the map first")
        columns = {c: values[fields.index(c)] for c in (*required, *optional) if c in fields}
        geoms = shapely.from_wkb(wkb) if geometry else np.full(len(fid), None, object)
        return _Layer(np.asarray(fid, np.int64), geoms, columns)


def _crs_key(crs: str | None) -> str:
    return "" if crs is None else crs.strip().upper()


def _fid_or_none(value: object) -> int | None:
    """An fid from a nullable integer column (pyogrio gives floats with NaN for nulls)."""
    if value is None:
        return None
    value = float(value)
    return int(value) if np.isfinite(value) else None


def _aligned(line: np.ndarray, baseline: np.ndarray) -> np.ndarray:
    """``line`` drawn in the baseline's direction (shared boundaries may be stored either way)."""
    forward = np.linalg.norm(line[0] - baseline[0]) + np.linalg.norm(line[-1] - baseline[-1])
    backward = np.linalg.norm(line[-1] - baseline[0]) + np.linalg.norm(line[0] - baseline[-1])
    return line[::-1] if backward < forward else line


def _side(baseline: shapely.LineString, boundary: shapely.Geometry | None, polygon: shapely.Geometry | None,
          sign: float, points: int) -> tuple[np.ndarray, bool]:
    """One boundary resampled to ``points``, and whether it had to be offset from the baseline."""
    base = shapely.get_coordinates(baseline)
    if boundary is not None and not shapely.is_empty(boundary):
        return resample_polyline(_aligned(shapely.get_coordinates(boundary), base), points), False
    length = shapely.length(baseline)
    usable = polygon is not None and not shapely.is_empty(polygon) and length > 0
    width = shapely.area(polygon) / length if usable else DEFAULT_LANE_WIDTH_M
    offset = shapely.get_coordinates(shapely.offset_curve(baseline, sign * width / 2))
    return resample_polyline(offset if len(offset) else base, points), True


@dataclass
class _Lanes:
    """Lanes and connectors collected for the record, with counts of what had to be made up or dropped."""

    ids: list[str] = field(default_factory=list)
    center: list[np.ndarray] = field(default_factory=list)
    left: list[np.ndarray] = field(default_factory=list)
    right: list[np.ndarray] = field(default_factory=list)
    has_light: list[bool] = field(default_factory=list)
    speed_limit: list[float] = field(default_factory=list)
    polygon: list[shapely.Geometry | None] = field(default_factory=list)
    roadblock: list[str | None] = field(default_factory=list)
    offset_sides: int = 0
    without_baseline: int = 0

    def add(self, ident: str, baseline: shapely.Geometry | None, left: shapely.Geometry | None,
            right: shapely.Geometry | None, polygon: shapely.Geometry | None, has_light: bool,
            points: int, speed_limit: object = None, roadblock: object = None) -> None:
        if baseline is None or shapely.is_empty(baseline):
            self.without_baseline += 1
            return
        limit = _float_or_nan(speed_limit)
        self.speed_limit.append(limit)
        self.polygon.append(polygon if polygon is not None and not shapely.is_empty(polygon) else None)
        fid = _fid_or_none(roadblock)
        self.roadblock.append(None if fid is None else str(fid))
        lft, lft_offset = _side(baseline, left, polygon, 1.0, points)
        rgt, rgt_offset = _side(baseline, right, polygon, -1.0, points)
        self.ids.append(ident)
        self.center.append(resample_polyline(shapely.get_coordinates(baseline), points))
        self.left.append(lft)
        self.right.append(rgt)
        self.has_light.append(has_light)
        self.offset_sides += lft_offset + rgt_offset


def _float_or_nan(value: object) -> float:
    """A nullable REAL column's value (pyogrio gives NaN or None for NULL); NaN for NULL, text or inf (the devkit
    takes any other value as the limit)."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        return float("nan")
    return value if np.isfinite(value) else float("nan")


def _by_fid(layer: _Layer, column: str) -> dict[int, shapely.Geometry]:
    """Geometry per (nullable) foreign-key value of ``column``."""
    out = {}
    for key, geom in zip(layer.columns[column], layer.geometry, strict=True):
        fid = _fid_or_none(key)
        if fid is not None and geom is not None:
            out[fid] = geom
    return out


def read_map(gpkg: Path, lane_points: int, crosswalk_points: int, map_id: str) -> MapRecord:
    """Lanes and connectors (centre + boundaries resampled to ``lane_points``) and crosswalks of one map."""
    pkg = _GeoPackage(gpkg)
    lanes = pkg.layer("lanes_polygons", ("left_boundary_fid", "right_boundary_fid"),
                      ("lane_group_fid", "lane_index", SPEED_LIMIT))
    connectors = pkg.layer("lane_connectors", ("traffic_light_stop_line_fids",),
                           ("exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", SPEED_LIMIT), geometry=False)
    widths = pkg.layer("gen_lane_connectors_scaled_width_polygons", ("lane_connector_fid",),
                       ("left_boundary_fid", "right_boundary_fid"))
    baselines = pkg.layer("baseline_paths", ("lane_fid", "lane_connector_fid"))
    boundaries = pkg.layer("boundaries")
    crosswalks = pkg.layer("crosswalks")
    intersections = pkg.layer("intersections")

    boundary = dict(zip(boundaries.fid.tolist(), boundaries.geometry, strict=True))
    lane_baseline = _by_fid(baselines, "lane_fid")
    connector_baseline = _by_fid(baselines, "lane_connector_fid")
    out = _Lanes()
    sides = (lanes.columns["left_boundary_fid"], lanes.columns["right_boundary_fid"])
    extra = (_column(lanes, SPEED_LIMIT), _column(lanes, "lane_group_fid"))
    for fid, polygon, left, right, limit, group in zip(lanes.fid.tolist(), lanes.geometry, *sides, *extra,
                                                       strict=True):
        out.add(lane_id(fid), lane_baseline.get(fid), boundary.get(_fid_or_none(left)),
                boundary.get(_fid_or_none(right)), polygon, False, lane_points, limit, group)
    width_row = {_fid_or_none(c): i for i, c in enumerate(widths.columns["lane_connector_fid"])}
    extra = (connectors.columns["traffic_light_stop_line_fids"], _column(connectors, SPEED_LIMIT),
             _column(connectors, "lane_group_connector_fid"))
    for fid, stop_lines, limit, group in zip(connectors.fid.tolist(), *extra, strict=True):
        row = width_row.get(fid)
        sides = [None, None]
        for k, column in enumerate(("left_boundary_fid", "right_boundary_fid")):
            if row is not None and column in widths.columns:
                sides[k] = boundary.get(_fid_or_none(widths.columns[column][row]))
        polygon = widths.geometry[row] if row is not None else None
        has_light = isinstance(stop_lines, str) and stop_lines.strip() != ""
        out.add(connector_id(fid), connector_baseline.get(fid), *sides, polygon, has_light, lane_points, limit, group)

    rings = shapely.get_exterior_ring(crosswalks.geometry)
    keep = ~shapely.is_missing(rings) & ~shapely.is_empty(rings)
    cross = [resample_polyline(shapely.get_coordinates(r), crosswalk_points) for r in rings[keep]]
    shape = (-1, lane_points, 2)
    areas = ~shapely.is_missing(intersections.geometry) & ~shapely.is_empty(intersections.geometry)
    record = MapRecord(
        map_id=map_id,
        lane_id=np.array(out.ids, dtype=object),
        lane_center=np.array(out.center, np.float64).reshape(shape),
        lane_left=np.array(out.left, np.float64).reshape(shape),
        lane_right=np.array(out.right, np.float64).reshape(shape),
        lane_has_light=np.array(out.has_light, bool),
        crosswalk_id=np.array([f"crosswalk_{f}" for f in crosswalks.fid[keep].tolist()], dtype=object),
        crosswalk_points=np.array(cross, np.float64).reshape(-1, crosswalk_points, 2),
        meta={"source": str(pkg.path), "crs": pkg.crs, "offset_boundary_sides": out.offset_sides,
              "dropped_without_baseline": out.without_baseline,
              "references": _references(lanes, connectors, widths, baselines, boundaries),
              "warnings": _speed_limit_warnings(pkg.path, out.speed_limit, lanes, connectors)},
        lane_speed_limit=np.array(out.speed_limit, np.float64),
        lane_polygon=_objects(out.polygon),
        lane_roadblock=_objects(out.roadblock),
        intersection_id=np.array([f"intersection_{f}" for f in intersections.fid[areas].tolist()], dtype=object),
        intersection_polygon=_objects(list(intersections.geometry[areas])),
    )
    return attach_links(record, *_lane_graph(lanes, connectors))


def _column(layer: _Layer, name: str) -> np.ndarray:
    """An optional column's values, all None where the layer lacks it."""
    return layer.columns[name] if name in layer.columns else np.full(len(layer.fid), None, object)


def _objects(values: list) -> np.ndarray:
    """A 1-D object array of ``values`` (np.array would unpack geometries or tuples)."""
    out = np.empty(len(values), object)
    out[:] = values
    return out


def _speed_limit_warnings(path: Path, limits: list[float], lanes: _Layer, connectors: _Layer) -> list[str]:
    """One line when some kept lanes or connectors have no speed limit (stored NaN), none when all have one."""
    absent = [name for name, layer in (("lanes_polygons", lanes), ("lane_connectors", connectors))
              if SPEED_LIMIT not in layer.columns]
    missing = int(np.isnan(np.asarray(limits, np.float64)).sum())
    if not missing:
        return []
    why = f"no {SPEED_LIMIT} column in {' and '.join(absent)}" if absent else f"{SPEED_LIMIT} NULL"
    return [f"{path}: {missing} of {len(limits)} lanes and lane connectors have no speed limit ({why}): stored NaN"]


def _references(lanes: _Layer, connectors: _Layer, widths: _Layer, baselines: _Layer,
                boundaries: _Layer) -> dict[str, dict[str, int]]:
    """Per kind, the non-null fids the reader looks up and those naming no row of their layer: connectors' entry
    (successor) and exit (predecessor) lanes, lanes' and connector polygons' boundaries, the lane or connector a
    baseline or connector polygon belongs to (owner)."""
    lane_fids, connector_fids, boundary_fids = (set(x.fid.tolist()) for x in (lanes, connectors, boundaries))
    sides = ("left_boundary_fid", "right_boundary_fid")
    targets = {
        "successor": [(connectors, "entry_lane_fid", lane_fids)],
        "predecessor": [(connectors, "exit_lane_fid", lane_fids)],
        "boundary": [(layer, side, boundary_fids) for layer in (lanes, widths) for side in sides],
        "owner": [(baselines, "lane_fid", lane_fids), (baselines, "lane_connector_fid", connector_fids),
                  (widths, "lane_connector_fid", connector_fids)],
    }
    out = {}
    for kind, columns in targets.items():
        fids = [(fid, known) for layer, column, known in columns
                for fid in map(_fid_or_none, layer.columns.get(column, ())) if fid is not None]
        out[kind] = {"references": len(fids), "dangling": sum(fid not in known for fid, known in fids)}
    return out


def _lane_graph(lanes: _Layer, connectors: _Layer) -> tuple[dict, dict, dict, dict]:
    """(successors, left, right, predecessors) by lane id, from the connectors' exit / entry lanes and the lane
    groups' order (the devkit's incoming / outgoing and adjacent edges); links to any fid, kept or not."""
    successors: dict[str, list[str]] = {}
    predecessors: dict[str, list[str]] = {}
    exits, entries = (connectors.columns.get(c, np.full(len(connectors.fid), None)) for c in
                      ("exit_lane_fid", "entry_lane_fid"))
    for fid, exit_fid, entry_fid in zip(connectors.fid.tolist(), exits, entries, strict=True):
        connector, leaves, enters = connector_id(fid), _fid_or_none(exit_fid), _fid_or_none(entry_fid)
        if leaves is not None:
            successors.setdefault(lane_id(leaves), []).append(connector)
            predecessors.setdefault(connector, []).append(lane_id(leaves))
        if enters is not None:
            successors.setdefault(connector, []).append(lane_id(enters))
            predecessors.setdefault(lane_id(enters), []).append(connector)
    left: dict[str, str] = {}
    right: dict[str, str] = {}
    if "lane_group_fid" in lanes.columns and "lane_index" in lanes.columns:
        slots = {}
        for fid, group, index in zip(lanes.fid.tolist(), lanes.columns["lane_group_fid"], lanes.columns["lane_index"],
                                     strict=True):
            group, index = _fid_or_none(group), _fid_or_none(index)
            if group is not None and index is not None:
                slots[(group, index)] = lane_id(fid)
        for (group, index), lane in slots.items():
            if (group, index - 1) in slots:
                left[lane] = slots[(group, index - 1)]
            if (group, index + 1) in slots:
                right[lane] = slots[(group, index + 1)]
    return successors, left, right, predecessors


def drivable_area(gpkg: Path) -> shapely.Geometry:
    """Union of road segments, intersections, generic drivable areas and car parks (the devkit's)."""
    pkg = _GeoPackage(gpkg)
    parts = np.concatenate([pkg.layer(name).geometry for name in DRIVABLE_LAYERS])
    parts = parts[~shapely.is_missing(parts)]
    return shapely.union_all(shapely.make_valid(parts))

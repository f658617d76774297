"""Write the city as the four nuPlan GeoPackage maps and the maps catalogue JSON.

The same city is placed in each map's own UTM zone (``MAP_ORIGINS``). Singapore is not mirrored to left-hand
traffic: its map is the right-hand city at a Singapore UTM position. ``nuplan_road_map`` reshapes the city's lane
graph the way a nuPlan map holds it, and ``MapIndex`` numbers every map object; the log writer
(``nuplan_log_writer``) reads both. Deterministic from the city: GDAL's timestamp is pinned and the layers are
written in the same order, so the maps are byte-identical run to run.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import shapely

from core.atomic import write_text_atomic
from pipelines.datasets.nuplan.schema import (
    MAP_LAYERS,
    MAPS,
    MAPS_JSON,
    META_LAYER,
    PROJECTED_CRS_KEY,
    STOP_POLYGON_TRAFFIC_LIGHT,
    MapSpec,
)
from pipelines.sample.city import Lane, RoadMap

MAP_ORIGINS: dict[str, tuple[float, float]] = {  # where the city origin sits in each map's UTM zone
    "us-nv-las-vegas-strip": (664000.0, 3997000.0),
    "us-ma-boston": (332000.0, 4690000.0),
    "us-pa-pittsburgh-hazelwood": (586000.0, 4477000.0),
    "sg-one-north": (365000.0, 143000.0),
}
GDAL_OPTIONS = {
    "OGR_CURRENT_DATE": "2021-06-01T00:00:00.000Z",  # gpkg_contents.last_change, pinned: byte-identical maps
    "OGR_SQLITE_SYNCHRONOUS": "OFF",  # no fsync per layer (10x faster); files are renamed only when complete
}
# The release leaves some speed limits unmapped (speed_limit_mps NULL): the sample leaves out those of every lane and
# connector of one roadblock (lane group / lane group connector) in UNMAPPED_SPEED_EVERY, by its fid.
UNMAPPED_SPEED_EVERY = 5
JOIN_PREFIX = "J_"  # the lane connectors that join consecutive lane groups of a road (``nuplan_road_map``)


def nuplan_road_map(road_map: RoadMap) -> RoadMap:
    """The city as a nuPlan map holds it: lanes meet only through lane connectors (the devkit's lane graph
    alternates lanes and connectors: a lane's outgoing edges are the connectors whose ``exit_lane_fid`` it is).
    Where the city links a lane straight to the next group's lane, that lane ends one vertex earlier (its boundaries
    too) and a connector ``J_<lane id>`` over the cut piece (one vertex step, 2 m) joins it to its successor, in a
    lane group connector ``J_<group id>`` per pair of groups. Intersection connectors are unchanged."""
    lanes = dict(road_map.lanes)
    boundaries = dict(road_map.boundaries)
    trimmed: set[str] = set()
    for lane in road_map.lanes.values():
        joins = [s for s in lane.successors if not road_map.lanes[s].is_connector] if not lane.is_connector else []
        if not joins:
            continue
        (successor,) = joins  # a city lane continues into at most one lane of the next group
        cid = f"{JOIN_PREFIX}{lane.lane_id}"
        pieces = {side: getattr(lane, side)[-2:] for side in ("centerline", "left_boundary", "right_boundary")}
        for bid in (lane.left_boundary_id, lane.right_boundary_id):  # shared by neighbours: cut once
            if bid not in trimmed:
                boundaries[bid] = boundaries[bid][:-1]
                trimmed.add(bid)
        boundaries[f"{cid}_bl"], boundaries[f"{cid}_br"] = pieces["left_boundary"], pieces["right_boundary"]
        lanes[cid] = Lane(cid, pieces["centerline"], pieces["left_boundary"], pieces["right_boundary"], f"{cid}_bl",
                          f"{cid}_br", (successor,), (lane.lane_id,), None, None, lane.speed_limit_mps,
                          f"{JOIN_PREFIX}{lane.group_id}", lane.lane_index, is_connector=True, turn="straight")
        lanes[lane.lane_id] = replace(
            lanes[lane.lane_id], centerline=lane.centerline[:-1], left_boundary=lane.left_boundary[:-1],
            right_boundary=lane.right_boundary[:-1],
            successors=tuple(cid if s == successor else s for s in lanes[lane.lane_id].successors))
        lanes[successor] = replace(lanes[successor], predecessors=tuple(
            cid if p == lane.lane_id else p for p in lanes[successor].predecessors))
    return replace(road_map, lanes=lanes, boundaries=boundaries)


@dataclass(frozen=True)
class MapIndex:
    """Integer fids of every city object, unique across the whole map, so roadblock ids never collide."""

    fids: dict[str, dict[str, int]]  # namespace -> city id -> fid
    lanes: tuple[Lane, ...]  # road lanes and connectors, in fid order
    connector_intersection: dict[str, int | None]  # connector lane id -> fid of the intersection holding it

    @staticmethod
    def build(road_map: RoadMap) -> MapIndex:
        namespaces = {
            "lane": list(road_map.lanes),
            "boundary": list(road_map.boundaries),
            "group": list(dict.fromkeys(lane.group_id for lane in road_map.lanes.values())),
            "stop": list(road_map.traffic_lights),
            "light": list(road_map.traffic_lights),
            "crosswalk": list(road_map.crosswalks),
            "intersection": list(road_map.intersections),
            "road_segment": list(road_map.road_segments),
            "carpark": list(road_map.carpark_areas),
            "walkway": list(road_map.walkways),
        }
        fids, next_fid = {}, 1
        for namespace, ids in namespaces.items():
            fids[namespace] = {key: next_fid + i for i, key in enumerate(ids)}
            next_fid += len(ids)
        return MapIndex(fids, tuple(road_map.lanes.values()), _connector_intersections(road_map, fids))

    def lane(self, lane_id: str) -> int:
        return self.fids["lane"][lane_id]

    def group_of(self, lane: Lane) -> int:
        return self.fids["group"][lane.group_id]


def _connector_intersections(road_map: RoadMap, fids: dict[str, dict[str, int]]) -> dict[str, int | None]:
    """The intersection polygon containing each connector's midpoint (None if it lies in none)."""
    ids = list(road_map.intersections)
    polygons = [shapely.Polygon(road_map.intersections[i]) for i in ids]
    found = {}
    for lane in road_map.lanes.values():
        if lane.is_connector:
            middle = shapely.Point(lane.centerline[len(lane.centerline) // 2])
            hits = [i for i, polygon in zip(ids, polygons, strict=True) if polygon.contains(middle)]
            found[lane.lane_id] = fids["intersection"][hits[0]] if hits else None
    return found


@dataclass(frozen=True)
class Layer:
    """One GPKG layer in the city frame: geometries (None for an attribute table) and equal-length columns."""

    name: str
    geometries: list[shapely.Geometry] | None
    columns: dict[str, list]


def _lane_polygon(left: np.ndarray, right: np.ndarray) -> shapely.Polygon:
    return shapely.Polygon(np.concatenate([left, right[::-1]]))


def _group_polygon(lanes: list[Lane]) -> shapely.Polygon:
    """A lane group's outline: its leftmost lane's left boundary and its rightmost lane's right boundary."""
    ordered = sorted(lanes, key=lambda lane: lane.lane_index)
    return _lane_polygon(ordered[0].left_boundary, ordered[-1].right_boundary)


def _area_layer(name: str, areas: dict[str, np.ndarray], fids: dict[str, int]) -> Layer:
    return Layer(name, [shapely.Polygon(ring) for ring in areas.values()], {"fid": [fids[i] for i in areas]})


def _speed_limit(index: MapIndex, lane: Lane) -> float | None:
    """``speed_limit_mps`` as the map holds it: the lane's limit, or None (NULL) for the unmapped roadblocks."""
    return None if index.group_of(lane) % UNMAPPED_SPEED_EVERY == 0 else lane.speed_limit_mps


def _lane_layers(index: MapIndex) -> list[Layer]:
    """Lanes, connectors, their baseline paths and per-connector polygons."""
    lanes = [lane for lane in index.lanes if not lane.is_connector]
    connectors = [lane for lane in index.lanes if lane.is_connector]
    boundary = index.fids["boundary"]
    stop = index.fids["stop"]
    return [
        Layer(
            "lanes_polygons",
            [_lane_polygon(lane.left_boundary, lane.right_boundary) for lane in lanes],
            {
                "fid": [index.lane(lane.lane_id) for lane in lanes],
                "lane_fid": [index.lane(lane.lane_id) for lane in lanes],
                "lane_group_fid": [index.group_of(lane) for lane in lanes],
                "lane_index": [lane.lane_index for lane in lanes],
                "left_boundary_fid": [boundary[lane.left_boundary_id] for lane in lanes],
                "right_boundary_fid": [boundary[lane.right_boundary_id] for lane in lanes],
                "speed_limit_mps": [_speed_limit(index, lane) for lane in lanes],
            },
        ),
        Layer(
            "lane_connectors",
            [shapely.LineString(lane.centerline) for lane in connectors],
            {
                "fid": [index.lane(lane.lane_id) for lane in connectors],
                "exit_lane_fid": [index.lane(lane.predecessors[0]) for lane in connectors],
                "entry_lane_fid": [index.lane(lane.successors[0]) for lane in connectors],
                "lane_group_connector_fid": [index.group_of(lane) for lane in connectors],
                "speed_limit_mps": [_speed_limit(index, lane) for lane in connectors],
                "traffic_light_stop_line_fids": [
                    str(stop[lane.signal_id]) if lane.signal_id else "" for lane in connectors
                ],
                "intersection_fid": [index.connector_intersection[lane.lane_id] for lane in connectors],
            },
        ),
        Layer(
            "baseline_paths",
            [shapely.LineString(lane.centerline) for lane in index.lanes],
            {
                "fid": [index.lane(lane.lane_id) for lane in index.lanes],
                "lane_fid": [None if lane.is_connector else index.lane(lane.lane_id) for lane in index.lanes],
                "lane_connector_fid": [
                    index.lane(lane.lane_id) if lane.is_connector else None for lane in index.lanes
                ],
            },
        ),
        Layer(
            "gen_lane_connectors_scaled_width_polygons",
            [_lane_polygon(lane.left_boundary, lane.right_boundary) for lane in connectors],
            {
                "fid": [index.lane(lane.lane_id) for lane in connectors],
                "lane_connector_fid": [index.lane(lane.lane_id) for lane in connectors],
                "left_boundary_fid": [boundary[lane.left_boundary_id] for lane in connectors],
                "right_boundary_fid": [boundary[lane.right_boundary_id] for lane in connectors],
            },
        ),
    ]


def _group_layers(road_map: RoadMap, index: MapIndex) -> list[Layer]:
    """Lane groups (roadblocks) and lane group connectors (roadblock connectors)."""
    groups: dict[str, list[Lane]] = {}
    for lane in index.lanes:
        groups.setdefault(lane.group_id, []).append(lane)
    roads = [members for members in groups.values() if not members[0].is_connector]
    joins = [members for members in groups.values() if members[0].is_connector]
    group = index.fids["group"]
    return [
        Layer(
            "lane_groups_polygons",
            [_group_polygon(members) for members in roads],
            {"fid": [group[members[0].group_id] for members in roads]},
        ),
        Layer(
            "lane_group_connectors",
            [_group_polygon(members) for members in joins],
            {
                "fid": [group[members[0].group_id] for members in joins],
                "from_lane_group_fid": [index.group_of(road_map.lanes[m[0].predecessors[0]]) for m in joins],
                "to_lane_group_fid": [index.group_of(road_map.lanes[m[0].successors[0]]) for m in joins],
                "intersection_fid": [index.connector_intersection[m[0].lane_id] for m in joins],
            },
        ),
    ]


def _feature_layers(road_map: RoadMap, index: MapIndex) -> list[Layer]:
    """Boundaries, stop lines, lights and the area layers."""
    fids = index.fids
    lights = road_map.traffic_lights
    return [
        Layer(
            "boundaries",
            [shapely.LineString(line) for line in road_map.boundaries.values()],
            {"fid": list(fids["boundary"].values())},
        ),
        Layer(
            "stop_polygons",
            [shapely.LineString(light.stop_line).buffer(0.5, cap_style="flat") for light in lights.values()],
            {
                "fid": [fids["stop"][i] for i in lights],
                "stop_polygon_type_fid": [STOP_POLYGON_TRAFFIC_LIGHT] * len(lights),
            },
        ),
        Layer(
            "traffic_lights",
            [shapely.Point(light.position) for light in lights.values()],
            {"fid": [fids["light"][i] for i in lights]},
        ),
        Layer(
            "crosswalks",
            [shapely.Polygon(c.polygon) for c in road_map.crosswalks.values()],
            {"fid": [fids["crosswalk"][i] for i in road_map.crosswalks]},
        ),
        _area_layer("intersections", road_map.intersections, fids["intersection"]),
        _area_layer("road_segments", road_map.road_segments, fids["road_segment"]),
        _area_layer("carpark_areas", road_map.carpark_areas, fids["carpark"]),
        _area_layer("walkways", road_map.walkways, fids["walkway"]),
        Layer("generic_drivable_areas", [], {"fid": []}),
        Layer("dubins_nodes", [], {"fid": []}),
    ]


def _meta_layer(spec: MapSpec) -> Layer:
    rows = {"name": spec.name, "version": spec.version, PROJECTED_CRS_KEY: spec.crs}
    return Layer(META_LAYER, None, {"key": list(rows), "value": list(rows.values())})


def _field(values: list) -> tuple[np.ndarray, np.ndarray | None]:
    """A GDAL field array and its null mask (None when nothing is null)."""
    present = [v for v in values if v is not None]
    if present and isinstance(present[0], str):
        return np.array(values, dtype=object), None
    dtype = np.int64 if all(isinstance(v, int | np.integer) for v in present) else np.float64
    mask = np.array([v is None for v in values], dtype=bool)
    data = np.array([0 if v is None else v for v in values], dtype=dtype)
    return data, (mask if mask.any() else None)


def _write_layer(path: Path, layer: Layer, spec: MapSpec, origin: np.ndarray, append: bool) -> None:
    fields = [_field(values) for values in layer.columns.values()]
    geometry_type = MAP_LAYERS[layer.name][0]
    geometry = None
    if layer.geometries is not None:
        moved = shapely.transform(np.array(layer.geometries, dtype=object), lambda xy: xy + origin)
        geometry = np.array(shapely.to_wkb(moved), dtype=object)
    pyogrio.raw.write(
        path,
        geometry,
        [data for data, _ in fields],
        list(layer.columns),
        field_mask=[m for _, m in fields],
        layer=layer.name,
        driver="GPKG",
        geometry_type=geometry_type,
        crs=spec.crs if geometry_type else None,
        append=append,
    )


@contextlib.contextmanager
def _gdal_options(options: dict[str, str]) -> Iterator[None]:
    """Set GDAL config options for the duration of a block, restoring the previous values."""
    previous = {name: pyogrio.get_gdal_config_option(name) for name in options}
    pyogrio.set_gdal_config_options(options)
    try:
        yield
    finally:
        pyogrio.set_gdal_config_options(previous)


def write_maps(road_map: RoadMap, index: MapIndex, maps_dir: Path) -> None:
    """All four maps (the devkit opens every one) and the maps catalogue JSON."""
    layers = _lane_layers(index) + _group_layers(road_map, index) + _feature_layers(road_map, index)
    catalogue = {}
    with _gdal_options(GDAL_OPTIONS):
        for spec in MAPS.values():
            path = maps_dir / spec.name / spec.version / "map.gpkg"
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_name("map.partial.gpkg")
            partial.unlink(missing_ok=True)
            map_layers = [*layers, _meta_layer(spec)]
            for i, layer in enumerate(map_layers):
                _write_layer(partial, layer, spec, np.array(MAP_ORIGINS[spec.name]), append=i > 0)
            os.replace(partial, path)
            catalogue[spec.name] = {"version": spec.version, "layers": _describe(map_layers)}
    write_text_atomic(maps_dir / MAPS_JSON, json.dumps(catalogue, indent=2, sort_keys=True) + "\n")


def _describe(layers: list[Layer]) -> dict[str, dict]:
    return {
        layer.name: {
            "geometry_type": MAP_LAYERS[layer.name][0],
            "feature_count": len(next(iter(layer.columns.values()))),
            "columns": list(layer.columns),
        }
        for layer in layers
    }

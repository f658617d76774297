"""Parse Lyft's ``semantic_map.pb`` once into world-frame lanes, crosswalks and traffic-light links.

Geometry follows l5kit: each element's vertices are cumulative cm deltas in the east-north-up frame at its
geo-frame origin (altitude and bearing ignored), converted ENU -> ECEF -> world with ``inv(world_to_ecef)``.

A file cut between elements still parses (a prefix of the repeated ``elements`` field is a valid MapFragment), so
the record's ``meta["references"]`` counts, per kind, the ids its elements name and those naming no element of
the map (``REFERENCE_KINDS``): the driver records them and fails or warns (docs/failure-modes.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.scene import LightState, MapRecord, resample_polyline
from pipelines.datasets import geo
from pipelines.datasets.lyft import map_pb
from pipelines.lane_graph import attach_links

FACE_COLOURS = {"signal_red_face": LightState.RED, "signal_yellow_face": LightState.YELLOW,
                "signal_green_face": LightState.GREEN}
# every id an element read names: its lanes_ahead, adjacent_lane_change_left/right and traffic_controls (a lane),
# face_states (a traffic light), traffic_lights (a crosswalk)
REFERENCE_KINDS = ("successor", "left", "right", "traffic_control", "light_face", "crosswalk_light")


@dataclass
class LyftMap:
    """The map record plus what turns per-frame active faces into per-lane light states."""

    record: MapRecord
    face_light: dict[str, str]  # face element id -> traffic light id
    face_colour: dict[str, LightState]
    lane_lights: dict[str, list[str]]  # lane id -> traffic lights in its traffic_controls


def _vertices(deltas_x, deltas_y, deltas_z, origin, ecef_to_world: np.ndarray) -> np.ndarray:
    enu = np.cumsum(np.stack([np.asarray(deltas_x, np.float64), np.asarray(deltas_y, np.float64),
                              np.asarray(deltas_z, np.float64)], axis=1), axis=0) / 100.0
    lat, lng = origin.lat_e7 * 1e-7, origin.lng_e7 * 1e-7
    return geo.transform_points(ecef_to_world, geo.enu_to_ecef(enu, lat, lng))[:, :2]


def read_semantic_map(path: Path, world_to_ecef: np.ndarray, lane_points: int, crosswalk_points: int,
                      map_id: str = "lyft") -> LyftMap:
    """Lanes (boundaries and the midline resampled to ``lane_points``), crosswalks, light links and the lane graph
    (successors = ``lanes_ahead``, predecessors its inverse, left / right = ``adjacent_lane_change_left/right``)."""
    try:
        fragment = map_pb.MapFragment.FromString(Path(path).read_bytes())
    except Exception as err:  # protobuf raises DecodeError, or worse on garbage
        raise ValueError(f"{path}: not a Lyft semantic map ({type(err).__name__})") from None
    ecef_to_world = np.linalg.inv(world_to_ecef)
    refs: dict[str, list[str]] = {kind: [] for kind in REFERENCE_KINDS}
    lanes, crosswalks = [], []
    face_light, face_colour, lane_lights, lights = {}, {}, {}, set()
    ahead, left_of, right_of = {}, {}, {}
    for element in fragment.elements:
        eid = element.id.id.decode("utf-8", errors="replace")
        kind = element.element.WhichOneof("element")
        if kind == "lane":
            lane = element.element.lane
            origin = lane.geo_frame.origin
            left = _vertices(lane.left_boundary.vertex_deltas_x_cm, lane.left_boundary.vertex_deltas_y_cm,
                             lane.left_boundary.vertex_deltas_z_cm, origin, ecef_to_world)
            right = _vertices(lane.right_boundary.vertex_deltas_x_cm, lane.right_boundary.vertex_deltas_y_cm,
                              lane.right_boundary.vertex_deltas_z_cm, origin, ecef_to_world)
            if len(left) == 0 or len(right) == 0:
                continue
            lanes.append((eid, left, right))
            lane_lights[eid] = [c.id.decode("utf-8", errors="replace") for c in lane.traffic_controls]
            ahead[eid] = [_text(a) for a in lane.lanes_ahead]
            left_of[eid], right_of[eid] = _text(lane.adjacent_lane_change_left), _text(lane.adjacent_lane_change_right)
            refs["successor"] += ahead[eid]
            refs["left"] += [left_of[eid]] if left_of[eid] else []
            refs["right"] += [right_of[eid]] if right_of[eid] else []
            refs["traffic_control"] += lane_lights[eid]
        elif kind == "traffic_control_element":
            tce = element.element.traffic_control_element
            which = tce.WhichOneof("Type")
            if which == "pedestrian_crosswalk" and len(tce.points_x_deltas_cm) > 1:
                ring = _vertices(tce.points_x_deltas_cm, tce.points_y_deltas_cm, tce.points_z_deltas_cm,
                                 tce.geo_frame.origin, ecef_to_world)
                crosswalks.append((eid, resample_polyline(np.vstack([ring, ring[:1]]), crosswalk_points)))
                refs["crosswalk_light"] += map(_text, tce.pedestrian_crosswalk.traffic_lights)
            elif which == "traffic_light":
                lights.add(eid)
                for face in map(_text, tce.traffic_light.face_states):
                    face_light[face] = eid
                    refs["light_face"].append(face)
            elif which in FACE_COLOURS:
                face_colour[eid] = FACE_COLOURS[which]
    lane_lights = {k: [x for x in v if x in lights] for k, v in lane_lights.items()}
    record = attach_links(_record(map_id, lanes, crosswalks, lane_lights, lane_points, crosswalk_points),
                          ahead, left_of, right_of)
    known = {_text(element.id) for element in fragment.elements}
    record.meta["references"] = {kind: {"references": len(ids), "dangling": sum(i not in known for i in ids)}
                                 for kind, ids in refs.items()}
    return LyftMap(record, face_light, face_colour, lane_lights)


def _text(global_id) -> str:
    """A GlobalId as its string key ("" when unset: proto3 leaves an absent link empty)."""
    return global_id.id.decode("utf-8", errors="replace")


def _record(map_id, lanes, crosswalks, lane_lights, lane_points, crosswalk_points) -> MapRecord:
    if not lanes and not crosswalks:
        return MapRecord.empty(map_id, lane_points, crosswalk_points)
    left = np.array([resample_polyline(lft, lane_points) for _, lft, _ in lanes]).reshape(-1, lane_points, 2)
    right = np.array([resample_polyline(rgt, lane_points) for _, _, rgt in lanes]).reshape(-1, lane_points, 2)
    return MapRecord(
        map_id=map_id,
        lane_id=np.array([eid for eid, _, _ in lanes], dtype=object),
        lane_center=(left + right) / 2,  # l5kit's midline: mean of the resampled boundaries
        lane_left=left,
        lane_right=right,
        lane_has_light=np.array([bool(lane_lights.get(eid)) for eid, _, _ in lanes], bool),
        crosswalk_id=np.array([eid for eid, _ in crosswalks], dtype=object),
        crosswalk_points=np.array([pts for _, pts in crosswalks]).reshape(-1, crosswalk_points, 2),
    )


def lane_light_rows(lyft_map: LyftMap, face_frame: np.ndarray, face_id: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame, lane id, state) rows for every lane whose light shows an ACTIVE face in a frame.

    ``face_frame``/``face_id`` list the ACTIVE faces of a scene. A light's colour is its highest-priority
    active face (red > yellow > green > unknown), a lane's state the highest over its lights. Lanes whose
    lights show nothing stay implicit (UNKNOWN), which keeps the table small on real maps.
    """
    rows: dict[tuple[int, str], LightState] = {}
    light_lanes = _lanes_by_light(lyft_map)
    for frame, face in zip(face_frame.tolist(), face_id.tolist(), strict=True):
        light = lyft_map.face_light.get(face)
        if light is None:
            continue
        colour = lyft_map.face_colour.get(face, LightState.UNKNOWN)
        for lane in light_lanes.get(light, ()):
            key = (frame, lane)
            rows[key] = max(rows.get(key, LightState.UNKNOWN), colour)
    keys = sorted(rows)
    return (np.array([k[0] for k in keys], np.int32), np.array([k[1] for k in keys], dtype=object),
            np.array([rows[k] for k in keys], np.int8))


def _lanes_by_light(lyft_map: LyftMap) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for lane, lights in lyft_map.lane_lights.items():
        for light in lights:
            out.setdefault(light, []).append(lane)
    return out

"""Write a simulated city as a Lyft Level 5 prediction release: scene zarrs, semantic map and meta.json.

The files follow l5kit 1.5 byte for byte in layout (see ``pipelines.datasets.lyft.schema`` and ``map_pb``), so the
Lyft reader serves the sample and the real data alike. The city frame (x east, y north) is placed at
``CITY_OFFSET_M`` inside Lyft's Palo Alto world frame, on its z = 0 plane. Map element ids are the city's
own ids, and the zarr's traffic-light ids are the same strings. meta.json holds ``world_to_ecef`` only:
there is no aerial image, so no ``ecef_to_aerial`` either.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numcodecs.blosc
import numpy as np
import zarr

from core.atomic import atomic_path, remove_path
from pipelines.datasets import geo
from pipelines.datasets.lyft import map_pb, schema
from pipelines.sample.city import AgentKind, Crosswalk, Lane, RoadMap, Signal, SimulatedCity, TrafficLight
from pipelines.sample.scenes import Span, cut_spans

# Ellipsoid point (h = 0) below the origin of Lyft's real world frame (its translation column
# (-2698767.44, -4293151.58, 3855164.76) lies 288 m under the ellipsoid); the world axes are ENU there.
WORLD_ORIGIN_LAT_LON = (37.4293427, -122.1543520)
WORLD_TO_ECEF = geo.world_to_ecef(*WORLD_ORIGIN_LAT_LON)
CITY_OFFSET_M = np.array([700.0, -1500.0])  # city-frame origin in the world frame, like real logs

# Agents and traffic lights are reported when within this distance of the ego (a lidar's useful range).
SENSOR_RADIUS_M = 60.0
SCENE_LENGTH_S = 25.0
FRAMES_PER_SCENE = (248, 250)  # inclusive range, as in the release
FRAME_DT_NS = (99_300_000, 99_800_000)  # inclusive range of the measured 10 Hz clock period
EPOCH_NS = 1_572_643_684_000_000_000  # Unix time (Nov 2019, Lyft's collection period) of simulation time 0
MAP_NAME = "sample_city"
MAX_ID_LENGTH = 16  # the zarr's "<U16" traffic-light id fields

# Probability the perception stack gives the true class: 0.8 at zero confidence up to 1.0.
TRUE_CLASS_FLOOR = 0.8
# UNKNOWN detections put at most this mass on real classes, below l5kit's 0.5 filter threshold.
UNKNOWN_MAX_REAL_MASS = 0.3

_RNG_SALT = 0x1F7  # separates this writer's random streams from the simulation's
_KIND_LABELS = {
    AgentKind.CAR: "PERCEPTION_LABEL_CAR",
    AgentKind.VAN: "PERCEPTION_LABEL_VAN",
    AgentKind.TRUCK: "PERCEPTION_LABEL_TRUCK",
    AgentKind.BUS: "PERCEPTION_LABEL_BUS",
    AgentKind.CYCLIST: "PERCEPTION_LABEL_CYCLIST",
    AgentKind.PEDESTRIAN: "PERCEPTION_LABEL_PEDESTRIAN",
    AgentKind.UNKNOWN: "PERCEPTION_LABEL_UNKNOWN",
}
_LABEL_OF_KIND = np.array([schema.PERCEPTION_LABELS.index(_KIND_LABELS[k]) for k in sorted(AgentKind)])
# Labels a detection can be confused with: UNKNOWN and every real class.
_CONFUSABLE = np.array([schema.PERCEPTION_LABELS.index("PERCEPTION_LABEL_UNKNOWN"),
                        *range(schema.REAL_AGENT_LABELS.start, schema.REAL_AGENT_LABELS.stop)])
# Face order inside a traffic light, with the suffix that makes the face's element id.
_FACES = ((Signal.RED, "r", "signal_red_face"), (Signal.YELLOW, "y", "signal_yellow_face"),
          (Signal.GREEN, "g", "signal_green_face"))
_ACTIVE = np.eye(len(schema.TL_FACE_LABELS), dtype=np.float32)[schema.TL_FACE_LABELS.index("ACTIVE")]
_INACTIVE = np.eye(len(schema.TL_FACE_LABELS), dtype=np.float32)[schema.TL_FACE_LABELS.index("INACTIVE")]
_TURN_TYPES = {"straight": "THROUGH", "left": "LEFT", "right": "RIGHT"}


def write_lyft(city: SimulatedCity, out_dir: Path, train_scenes: int, validate_scenes: int) -> None:
    """Write ``train.zarr`` (the first ``train_scenes`` spans), ``validate.zarr``, the map and meta.json.

    With ``validate_scenes == 0`` there is no ``validate.zarr`` (a stale one is removed).
    """
    if train_scenes < 1 or validate_scenes < 0:
        raise ValueError(f"need at least one train scene and no negative count, got "
                         f"train_scenes={train_scenes} and validate_scenes={validate_scenes}")
    write_lyft_splits(city, out_dir, (("train", train_scenes), ("validate", validate_scenes)))


def write_lyft_splits(city: SimulatedCity, out_dir: Path, splits: tuple[tuple[str, int], ...]) -> None:
    """Write ``scenes/<name>.zarr`` for each (name, scene count), consecutive spans in that order, beside the map
    and meta.json; a count of 0 removes a stale zarr of that name. Zarrs of other names are left alone, so a
    benchmark split (``pipelines.sample.benchmark``) can sit beside the sample's."""
    if not city.hosts:
        raise ValueError("the simulated city has no host drives to cut scenes from")
    face_ids = _face_ids(city.road_map)
    spans = cut_spans(city.hosts, sum(count for _, count in splits), SCENE_LENGTH_S)
    out_dir = Path(out_dir)
    (out_dir / "semantic_map").mkdir(parents=True, exist_ok=True)
    (out_dir / "scenes").mkdir(exist_ok=True)
    with atomic_path(out_dir / "semantic_map" / "semantic_map.pb") as tmp:
        tmp.write_bytes(lyft_map_bytes(city, face_ids))
    first = 0
    for name, count in splits:
        if count == 0:
            remove_path(out_dir / "scenes" / f"{name}.zarr")
            continue
        tables = _zarr_tables(city, spans[first:first + count], first, face_ids)
        with atomic_path(out_dir / "scenes" / f"{name}.zarr") as tmp:
            _write_zarr(tmp, tables)
        first += count
    with atomic_path(out_dir / "meta.json") as tmp:
        tmp.write_text(json.dumps({"world_to_ecef": WORLD_TO_ECEF.tolist()}, indent=2) + "\n")


def lyft_map_bytes(city: SimulatedCity, face_ids: dict | None = None) -> bytes:
    """The semantic map's bytes: the same for every traffic seed (the road network does not depend on it)."""
    face_ids = _face_ids(city.road_map) if face_ids is None else face_ids
    return _map_fragment(city.road_map, face_ids).SerializeToString(deterministic=True)


# ---------------------------------------------------------------------------------------------- zarr


@dataclass(frozen=True)
class _SceneRows:
    """One scene's rows; frames still lack their intervals, which need the global row counts."""

    frames: np.ndarray
    agents: np.ndarray
    faces: np.ndarray
    agents_per_frame: np.ndarray
    faces_per_frame: np.ndarray


def _zarr_tables(city: SimulatedCity, spans: list[Span], first_index: int,
                 face_ids: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """The four arrays of one zarr; span ``k`` draws from its own random stream so splits don't interact."""
    parts = [_scene_rows(city, span, np.random.default_rng([city.seed, _RNG_SALT, k]), face_ids)
             for k, span in enumerate(spans, first_index)]
    scenes = np.zeros(len(spans), schema.SCENE_DTYPE)
    scenes["frame_index_interval"] = _intervals(np.array([len(p.frames) for p in parts]))
    scenes["host"] = [f"host-a{101 + span.host:03d}" for span in spans]
    scenes["start_time"] = [EPOCH_NS + round(span.start_s * 1e9) for span in spans]
    scenes["end_time"] = [EPOCH_NS + round(span.end_s * 1e9) for span in spans]
    frames = np.concatenate([p.frames for p in parts])
    frames["agent_index_interval"] = _intervals(np.concatenate([p.agents_per_frame for p in parts]))
    frames["traffic_light_faces_index_interval"] = _intervals(
        np.concatenate([p.faces_per_frame for p in parts]))
    return {schema.SCENES: scenes, schema.FRAMES: frames,
            schema.AGENTS: np.concatenate([p.agents for p in parts]),
            schema.TL_FACES: np.concatenate([p.faces for p in parts])}


def _intervals(counts: np.ndarray) -> np.ndarray:
    """Contiguous half-open [start, end) row ranges holding ``counts`` rows each, from row 0."""
    ends = np.cumsum(counts, dtype=np.int64)
    return np.stack([ends - counts, ends], axis=1)


def _scene_rows(city: SimulatedCity, span: Span, rng: np.random.Generator,
                face_ids: dict[str, list[str]]) -> _SceneRows:
    timestamps = _frame_timestamps(span, rng)
    times_s = (timestamps - EPOCH_NS) * 1e-9
    position, yaw, velocity, present = city.tracks.sample(times_s)
    ego_xy, ego_yaw = position[:, span.agent_index], yaw[:, span.agent_index]
    frames = np.zeros(len(timestamps), schema.FRAME_DTYPE)
    frames["timestamp"] = timestamps
    frames["ego_translation"][:, :2] = ego_xy + CITY_OFFSET_M
    frames["ego_rotation"] = _yaw_rotations(ego_yaw)

    seen = present & _within_sensor(position, ego_xy)
    seen[:, span.agent_index] = False
    frame, agent = np.nonzero(seen)
    agents = np.zeros(len(frame), schema.AGENT_DTYPE)
    agents["centroid"] = position[frame, agent] + CITY_OFFSET_M
    agents["extent"] = city.tracks.extent[agent]
    agents["yaw"] = np.mod(yaw[frame, agent] + np.pi, 2 * np.pi) - np.pi
    agents["velocity"] = velocity[frame, agent]
    agents["track_id"] = agent + 1
    agents["label_probabilities"] = _label_probabilities(
        city.tracks.kind[agent], city.tracks.confidence[agent], rng)
    faces, faces_per_frame = _face_rows(city, times_s, ego_xy, face_ids)
    return _SceneRows(frames, agents, faces, seen.sum(axis=1), faces_per_frame)


def _frame_timestamps(span: Span, rng: np.random.Generator) -> np.ndarray:
    """Frame times (ns) of a jittered ~10 Hz clock, starting at a random point so the scene fits its span."""
    count = rng.integers(FRAMES_PER_SCENE[0], FRAMES_PER_SCENE[1] + 1)
    offsets = np.concatenate([[0], np.cumsum(rng.integers(FRAME_DT_NS[0], FRAME_DT_NS[1] + 1, count - 1))])
    slack = round((span.end_s - span.start_s) * 1e9) - offsets[-1]
    return EPOCH_NS + round(span.start_s * 1e9) + rng.integers(0, slack) + offsets


def _yaw_rotations(yaw: np.ndarray) -> np.ndarray:
    """3x3 rotations about z."""
    rotation = np.zeros((len(yaw), 3, 3))
    rotation[:, 0, 0] = rotation[:, 1, 1] = np.cos(yaw)
    rotation[:, 1, 0] = np.sin(yaw)
    rotation[:, 0, 1] = -rotation[:, 1, 0]
    rotation[:, 2, 2] = 1.0
    return rotation


def _within_sensor(points: np.ndarray, ego_xy: np.ndarray) -> np.ndarray:
    """(frames, K) mask of points (frames, K, 2) or (K, 2) within the sensor radius of each frame's ego."""
    return np.linalg.norm(points - ego_xy[:, None], axis=-1) <= SENSOR_RADIUS_M


def _label_probabilities(kind: np.ndarray, confidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The true class gets most mass; the rest is spread at random over the other confusable labels."""
    true_label = _LABEL_OF_KIND[kind]
    unknown = kind == AgentKind.UNKNOWN
    p_true = np.where(unknown, 1.0 - UNKNOWN_MAX_REAL_MASS * confidence,
                      TRUE_CLASS_FLOOR + (1.0 - TRUE_CLASS_FLOOR) * confidence)
    spread = rng.dirichlet(np.ones(len(_CONFUSABLE)), size=len(kind))
    spread[_CONFUSABLE[None, :] == true_label[:, None]] = 0.0
    spread /= spread.sum(axis=1, keepdims=True)
    probabilities = np.zeros((len(kind), len(schema.PERCEPTION_LABELS)))
    probabilities[:, _CONFUSABLE] = spread * (1.0 - p_true)[:, None]
    probabilities[np.arange(len(kind)), true_label] = p_true
    return probabilities


def _face_rows(city: SimulatedCity, times_s: np.ndarray, ego_xy: np.ndarray,
               face_ids: dict[str, list[str]]) -> tuple[np.ndarray, np.ndarray]:
    """Every face of every traffic light in sensor range, ACTIVE where its colour is the signal's."""
    lights = list(city.road_map.traffic_lights.values())
    columns = [city.signal_ids.index(light.signal_id) for light in lights]
    colours = city.signal_state_at(times_s)[:, columns]
    seen = _within_sensor(np.array([light.position for light in lights]).reshape(-1, 2), ego_xy)
    frame, light = (np.repeat(index, len(_FACES)) for index in np.nonzero(seen))
    face = np.tile(np.arange(len(_FACES)), len(frame) // len(_FACES))
    faces = np.zeros(len(frame), schema.TL_FACE_DTYPE)
    face_table = np.array([face_ids[lt.signal_id] for lt in lights], dtype=str)
    faces["face_id"] = face_table.reshape(len(lights), len(_FACES))[light, face]
    faces["traffic_light_id"] = np.array([lt.signal_id for lt in lights])[light]
    active = colours[frame, light] == np.array([colour for colour, _, _ in _FACES])[face]
    faces["traffic_light_face_status"] = np.where(active[:, None], _ACTIVE, _INACTIVE)
    return faces, len(_FACES) * seen.sum(axis=1)


def _write_zarr(path: Path, tables: dict[str, np.ndarray]) -> None:
    """A zarr format 2 group exactly like l5kit's: full (padded) chunks, Blosc lz4, zero fill."""
    root = zarr.open_group(zarr.DirectoryStore(str(path)), mode="w")
    root.attrs.update(format_version=schema.FORMAT_VERSION, labels=schema.PERCEPTION_LABELS)
    with _single_threaded_blosc():
        for name, data in tables.items():
            root.create_dataset(name, data=data, chunks=(schema.CHUNK_ROWS[name],), dtype=schema.DTYPES[name],
                                compressor=schema.COMPRESSOR, filters=None, fill_value=0, order="C",
                                write_empty_chunks=True)


@contextmanager
def _single_threaded_blosc() -> Iterator[None]:
    """Threaded Blosc stores blocks in completion order; one thread makes the chunk bytes reproducible."""
    previous = numcodecs.blosc.use_threads
    numcodecs.blosc.use_threads = False
    try:
        yield
    finally:
        numcodecs.blosc.use_threads = previous


# ----------------------------------------------------------------------------------------------- map


def _face_ids(road_map: RoadMap) -> dict[str, list[str]]:
    """Face element ids per traffic light, after checking every map id is unique and fits the zarr."""
    faces = {signal: [f"{signal}_{suffix}" for _, suffix, _ in _FACES] for signal in road_map.traffic_lights}
    all_faces = [face for per_light in faces.values() for face in per_light]
    ids = [*road_map.lanes, *road_map.crosswalks, *road_map.traffic_lights, *all_faces]
    if len(set(ids)) != len(ids):
        raise ValueError("lane, crosswalk, traffic light and face ids must be unique across the map")
    too_long = [face for face in all_faces if len(face) > MAX_ID_LENGTH or not face.isascii()]
    if too_long:
        raise ValueError(f"face ids must be ASCII of at most {MAX_ID_LENGTH} characters: {too_long[0]!r}")
    return faces


def _map_fragment(road_map: RoadMap, face_ids: dict[str, list[str]]) -> map_pb.MapFragment:
    elements = [_lane_element(lane) for lane in road_map.lanes.values()]
    elements += [_crosswalk_element(crosswalk) for crosswalk in road_map.crosswalks.values()]
    for light in road_map.traffic_lights.values():
        elements += _light_elements(light, face_ids[light.signal_id])
    return map_pb.MapFragment(name=MAP_NAME, elements=elements)


def _world_xyz(points: np.ndarray) -> np.ndarray:
    """World coordinates (N, 3) of city-frame points (N, 2)."""
    points = np.atleast_2d(points) + CITY_OFFSET_M
    return np.column_stack([points, np.zeros(len(points))])


def _lat_lng_e7(points: np.ndarray) -> np.ndarray:
    """(N, 2) lat/lng in 1e-7 degrees of city-frame points (N, 2), rounded to the stored integers."""
    lat, lng, _ = geo.ecef_to_geodetic(geo.transform_points(WORLD_TO_ECEF, _world_xyz(points)))
    return np.rint(np.column_stack([lat, lng]) * 1e7).astype(np.int64)


def _new_element(element_id: str, points: np.ndarray) -> map_pb.MapElement:
    """A map element with its id and the lat/lng box around its points."""
    element = map_pb.MapElement()
    element.id.id = element_id.encode()
    lat_lng = _lat_lng_e7(points)
    box = element.bounding_box
    box.south_west.lat_e7, box.south_west.lng_e7 = lat_lng.min(axis=0).tolist()
    box.north_east.lat_e7, box.north_east.lng_e7 = lat_lng.max(axis=0).tolist()
    return element


def _set_geo_frame(frame: map_pb.GeoFrame, anchor: np.ndarray) -> tuple[float, float]:
    """Anchor an ENU frame at (the e7-rounded lat/lng of) a city point; returns the exact origin in degrees.

    Altitude and bearing are 0: l5kit ignores both, so geometry must not depend on them.
    """
    lat_e7, lng_e7 = _lat_lng_e7(anchor)[0].tolist()
    frame.origin.lat_e7, frame.origin.lng_e7, frame.origin.altitude_cm = lat_e7, lng_e7, 0
    frame.bearing_degrees = 0.0
    return lat_e7 * 1e-7, lng_e7 * 1e-7


def _put_deltas(message, field_pattern: str, points: np.ndarray, origin: tuple[float, float]) -> None:
    """Store points as x/y/z cm deltas (fields ``field_pattern.format(axis)``) in the ENU frame at ``origin``.

    Absolute ENU positions are rounded before differencing, so rounding errors never accumulate.
    """
    ecef = geo.transform_points(WORLD_TO_ECEF, _world_xyz(points))
    enu_cm = np.rint(geo.ecef_to_enu(ecef, *origin) * 100.0).astype(np.int64)
    for axis, deltas in zip("xyz", np.diff(enu_cm, axis=0, prepend=0).T, strict=True):
        getattr(message, field_pattern.format(axis)).extend(deltas.tolist())


def _global_id(element_id: str) -> map_pb.GlobalId:
    return map_pb.GlobalId(id=element_id.encode())


def _lane_element(lane: Lane) -> map_pb.MapElement:
    element = _new_element(lane.lane_id, np.concatenate([lane.left_boundary, lane.right_boundary]))
    msg = element.element.lane
    origin = _set_geo_frame(msg.geo_frame, lane.centerline[0])
    _put_deltas(msg.left_boundary, "vertex_deltas_{}_cm", lane.left_boundary, origin)
    _put_deltas(msg.right_boundary, "vertex_deltas_{}_cm", lane.right_boundary, origin)
    msg.lanes_ahead.extend(_global_id(successor) for successor in lane.successors)
    if lane.left_neighbour is not None:
        msg.adjacent_lane_change_left.id = lane.left_neighbour.encode()
    if lane.right_neighbour is not None:
        msg.adjacent_lane_change_right.id = lane.right_neighbour.encode()
    if lane.signal_id is not None:
        msg.traffic_controls.append(_global_id(lane.signal_id))
    msg.can_have_parked_cars = lane.can_have_parked_cars
    if lane.is_connector:
        msg.turn_type_in_parent_junction = map_pb.Lane.TurnType.Value(_TURN_TYPES[lane.turn])
    return element


def _crosswalk_element(crosswalk: Crosswalk) -> map_pb.MapElement:
    element = _new_element(crosswalk.crosswalk_id, crosswalk.polygon)
    tce = element.element.traffic_control_element
    origin = _set_geo_frame(tce.geo_frame, crosswalk.polygon[0])
    _put_deltas(tce, "points_{}_deltas_cm", crosswalk.polygon, origin)
    tce.geometry_type = map_pb.TrafficControlElement.GeometryType.Value("POLYGON")
    tce.pedestrian_crosswalk.SetInParent()
    if crosswalk.signal_id is not None:
        tce.pedestrian_crosswalk.traffic_lights.append(_global_id(crosswalk.signal_id))
    return element


def _light_elements(light: TrafficLight, face_ids: list[str]) -> list[map_pb.MapElement]:
    """The traffic light element, then its red, yellow and green face elements: all points at its head."""
    elements = [_point_element(element_id, light.position) for element_id in (light.signal_id, *face_ids)]
    elements[0].element.traffic_control_element.traffic_light.face_states.extend(map(_global_id, face_ids))
    for element, (_, _, field) in zip(elements[1:], _FACES, strict=True):
        getattr(element.element.traffic_control_element, field).SetInParent()
    return elements


def _point_element(element_id: str, position: np.ndarray) -> map_pb.MapElement:
    """A traffic control element located by its geo frame origin alone (POINT geometry has no deltas)."""
    element = _new_element(element_id, position)
    tce = element.element.traffic_control_element
    _set_geo_frame(tce.geo_frame, position)
    tce.geometry_type = map_pb.TrafficControlElement.GeometryType.Value("POINT")
    return element

"""The Lyft sample must be indistinguishable in format from the real release and faithful to the simulation.

Expectations come from the format reference, written out literally here, and from independent re-computations:
zarr chunks are read with numcodecs alone, the semantic map with a hand-written protobuf wire-format walker,
and geodesy with a separate transcription of the WGS84 formulas.
"""

from __future__ import annotations

import base64
import json
from collections import defaultdict
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.datasets import geo
from pipelines.datasets.lyft import map_pb
from pipelines.sample import lyft_writer
from pipelines.sample.city import AgentKind, SimulatedCity
from pipelines.sample.lyft_writer import CITY_OFFSET_M, EPOCH_NS, SENSOR_RADIUS_M, write_lyft
from pipelines.sample.scenes import cut_spans

SPLITS = ("train", "validate")
ARRAYS = ("scenes", "frames", "agents", "traffic_light_faces")
DTYPES = {  # l5kit 1.5, as .zarray spells them
    "scenes": [["frame_index_interval", "<i8", [2]], ["host", "<U16"], ["start_time", "<i8"],
               ["end_time", "<i8"]],
    "frames": [["timestamp", "<i8"], ["agent_index_interval", "<i8", [2]],
               ["traffic_light_faces_index_interval", "<i8", [2]], ["ego_translation", "<f8", [3]],
               ["ego_rotation", "<f8", [3, 3]]],
    "agents": [["centroid", "<f8", [2]], ["extent", "<f4", [3]], ["yaw", "<f4"], ["velocity", "<f4", [2]],
               ["track_id", "<u8"], ["label_probabilities", "<f4", [17]]],
    "traffic_light_faces": [["face_id", "<U16"], ["traffic_light_id", "<U16"],
                            ["traffic_light_face_status", "<f4", [3]]],
}
ITEMSIZES = {"scenes": 96, "frames": 136, "agents": 116, "traffic_light_faces": 140}
CHUNKS = {"scenes": 10_000, "frames": 10_000, "agents": 20_000, "traffic_light_faces": 10_000}
COMPRESSOR = {"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 1, "blocksize": 0}
LABELS = ["PERCEPTION_LABEL_NOT_SET", "PERCEPTION_LABEL_UNKNOWN", "PERCEPTION_LABEL_DONTCARE",
          "PERCEPTION_LABEL_CAR", "PERCEPTION_LABEL_VAN", "PERCEPTION_LABEL_TRAM", "PERCEPTION_LABEL_BUS",
          "PERCEPTION_LABEL_TRUCK", "PERCEPTION_LABEL_EMERGENCY_VEHICLE", "PERCEPTION_LABEL_OTHER_VEHICLE",
          "PERCEPTION_LABEL_BICYCLE", "PERCEPTION_LABEL_MOTORCYCLE", "PERCEPTION_LABEL_CYCLIST",
          "PERCEPTION_LABEL_MOTORCYCLIST", "PERCEPTION_LABEL_PEDESTRIAN", "PERCEPTION_LABEL_ANIMAL",
          "AVRESEARCH_LABEL_DONTCARE"]
KIND_LABEL = {AgentKind.CAR: 3, AgentKind.VAN: 4, AgentKind.TRUCK: 7, AgentKind.BUS: 6, AgentKind.CYCLIST: 12,
              AgentKind.PEDESTRIAN: 14, AgentKind.UNKNOWN: 1}
REAL_WORLD_TO_ECEF_T = np.array([-2698767.44, -4293151.58, 3855164.76])
ACTIVE, INACTIVE = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]
FACE_FIELDS = {11: 2, 12: 1, 13: 0}  # signal_red/yellow/green_face field number -> Signal value
TURN_TYPES = {"none": 0, "straight": 1, "left": 2, "right": 4}  # Lane.TurnType: UNKNOWN, THROUGH, LEFT, RIGHT


# ------------------------------------------------------------------------------------- independent readers


def read_array(path: Path) -> np.ndarray:
    """An array read with numcodecs and numpy only, trusting nothing but the .zarray it finds."""
    meta = json.loads((path / ".zarray").read_text())
    dtype = np.dtype([tuple(field) for field in meta["dtype"]])
    chunks = [numcodecs.Blosc().decode((path / str(i)).read_bytes())
              for i in range(-(-meta["shape"][0] // meta["chunks"][0]))]
    return np.frombuffer(b"".join(bytes(c) for c in chunks), dtype=dtype)[:meta["shape"][0]]


def varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = buf[i]
        value |= (byte & 0x7F) << shift
        i, shift = i + 1, shift + 7
        if byte < 0x80:
            return value, i


def fields(buf: bytes) -> dict[int, list]:
    """One protobuf message: field number -> raw values (int for varint/fixed, bytes if length-delimited)."""
    out, i = defaultdict(list), 0
    while i < len(buf):
        key, i = varint(buf, i)
        wire = key & 7
        if wire == 0:
            value, i = varint(buf, i)
        elif wire == 2:
            size, i = varint(buf, i)
            value, i = buf[i:i + size], i + size
        elif wire in (1, 5):
            width = 8 if wire == 1 else 4
            value, i = int.from_bytes(buf[i:i + width], "little"), i + width
        else:
            raise AssertionError(f"unexpected wire type {wire}")
        out[key >> 3].append(value)
    return out


def zigzag(n: int) -> int:
    return (n >> 1) ^ -(n & 1)


def sint32s(values: list) -> list[int]:
    """A repeated sint32, packed (bytes) or not (ints)."""
    out = []
    for value in values:
        if isinstance(value, bytes):
            i = 0
            while i < len(value):
                raw, i = varint(value, i)
                out.append(zigzag(raw))
        else:
            out.append(zigzag(value))
    return out


def sfixed32(value: int) -> int:
    return value - (1 << 32) if value >= 1 << 31 else value


def ids(values: list[bytes]) -> list[str]:
    return [fields(v)[1][0].decode() for v in values]


def origin(geo_frame: bytes) -> tuple[int, int]:
    location = fields(fields(geo_frame)[1][0])
    return sfixed32(location[1][0]), sfixed32(location[2][0])


def deltas(message: dict, first_field: int) -> np.ndarray:
    return np.array([sint32s(message[first_field + k]) for k in range(3)], dtype=np.int64).T


def decode_map(path: Path) -> tuple[dict, dict]:
    """(lanes, traffic control elements) by id, straight from the wire format."""
    lanes, controls = {}, {}
    for raw in fields(path.read_bytes())[2]:
        element = fields(raw)
        element_id = ids(element[1])[0]
        body = fields(element[2][0])
        if 3 in body:
            lane = fields(body[3][0])
            lanes[element_id] = {
                "origin": origin(lane[2][0]),
                "left": deltas(fields(lane[3][0]), 1), "right": deltas(fields(lane[4][0]), 1),
                "ahead": ids(lane[5]), "left_lane": ids(lane[6]), "right_lane": ids(lane[7]),
                "controls": ids(lane[8]), "parked": bool(lane[10] and lane[10][-1]),
                "turn": lane[13][-1] if lane[13] else 0,
            }
        else:
            tce = fields(body[4][0])
            kind = next(n for n in (11, 12, 13, 16, 29) if n in tce)
            links = fields(tce[kind][0])
            controls[element_id] = {
                "origin": origin(tce[2][0]), "points": deltas(tce, 3),
                "geometry": tce[48][-1] if tce[48] else 0,
                "kind": kind, "links": ids(links[1] if kind == 16 else links[3]),
            }
    return lanes, controls


# ------------------------------------------------------------------------------------ independent geodesy


WGS84_A, WGS84_F = 6378137.0, 1 / 298.257223563


def oracle_enu_to_ecef(enu: np.ndarray, lat_deg: float, lng_deg: float) -> np.ndarray:
    """ENU -> ECEF as road_network.proto's comment constructs it (sphere normal, cross products)."""
    lat, lng = np.radians(lat_deg), np.radians(lng_deg)
    up = np.array([np.cos(lng) * np.cos(lat), np.sin(lng) * np.cos(lat), np.sin(lat)])
    east = np.cross([0.0, 0.0, 1.0], up)
    east /= np.linalg.norm(east)
    north = np.cross(up, east)
    e2 = 1 - (1 - WGS84_F) ** 2
    normal = WGS84_A / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    start = np.array([up[0] * normal, up[1] * normal, up[2] * normal * (1 - e2)])
    return start + enu @ np.stack([east, north, up])


def geo_to_city(points_cm: np.ndarray, lat_lng_e7: tuple[int, int], world_to_ecef: np.ndarray) -> np.ndarray:
    """Map deltas -> local ENU -> ECEF -> world (inverse of meta.json's matrix) -> city frame, (N, 3)."""
    enu = np.cumsum(points_cm, axis=0) / 100.0
    ecef = oracle_enu_to_ecef(enu, lat_lng_e7[0] * 1e-7, lat_lng_e7[1] * 1e-7)
    world = (np.linalg.inv(world_to_ecef) @ np.column_stack([ecef, np.ones(len(ecef))]).T).T[:, :3]
    return world - [*CITY_OFFSET_M, 0.0]


# -------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def lyft(sample_root: Path) -> Path:
    return sample_root / "lyft"


@pytest.fixture(scope="module")
def tables(lyft: Path) -> dict[str, dict[str, np.ndarray]]:
    return {split: {name: read_array(lyft / "scenes" / f"{split}.zarr" / name) for name in ARRAYS}
            for split in SPLITS}


@pytest.fixture(scope="module")
def decoded_map(lyft: Path) -> tuple[dict, dict]:
    return decode_map(lyft / "semantic_map" / "semantic_map.pb")


@pytest.fixture(scope="module")
def world_to_ecef(lyft: Path) -> np.ndarray:
    return np.array(json.loads((lyft / "meta.json").read_text())["world_to_ecef"])


@pytest.fixture(scope="module")
def scene_spans(tables, sample_city: SimulatedCity) -> dict[str, list]:
    """The spans each split's scenes must come from: cut_spans, train first."""
    n_train, n_val = (len(tables[split]["scenes"]) for split in SPLITS)
    spans = cut_spans(sample_city.hosts, n_train + n_val, 25.0)
    return {"train": spans[:n_train], "validate": spans[n_train:]}


def scene_slices(table: dict[str, np.ndarray]):
    """(scene index, frames of the scene, the scene's sim times in s)."""
    for k, (start, end) in enumerate(table["scenes"]["frame_index_interval"]):
        frames = table["frames"][start:end]
        yield k, frames, (frames["timestamp"] - EPOCH_NS) * 1e-9


# ----------------------------------------------------------------------------------------- zarr format


@pytest.mark.parametrize("split", SPLITS)
def test_format_2_layout_on_disk(lyft: Path, split: str) -> None:
    root = lyft / "scenes" / f"{split}.zarr"
    assert json.loads((root / ".zgroup").read_text()) == {"zarr_format": 2}
    assert not list(root.rglob("zarr.json"))
    assert sorted(p.name for p in root.iterdir()) == sorted([".zattrs", ".zgroup", *ARRAYS])
    attrs = json.loads((root / ".zattrs").read_text())
    assert attrs == {"format_version": 2, "labels": LABELS}
    for name in ARRAYS:
        meta = json.loads((root / name / ".zarray").read_text())
        expected_chunks = {str(i) for i in range(-(-meta["shape"][0] // CHUNKS[name]))}
        assert {p.name for p in (root / name).iterdir()} == {".zarray"} | expected_chunks


@pytest.mark.parametrize("split", SPLITS)
@pytest.mark.parametrize("name", ARRAYS)
def test_array_metadata(lyft: Path, split: str, name: str) -> None:
    meta = json.loads((lyft / "scenes" / f"{split}.zarr" / name / ".zarray").read_text())
    assert meta["zarr_format"] == 2
    assert meta["dtype"] == DTYPES[name]
    assert np.dtype([tuple(f) for f in meta["dtype"]]).itemsize == ITEMSIZES[name]
    assert meta["chunks"] == [CHUNKS[name]]
    assert meta["compressor"] == COMPRESSOR
    assert meta["filters"] is None
    assert meta["order"] == "C"
    assert base64.b64decode(meta["fill_value"]) == bytes(ITEMSIZES[name])
    assert meta["shape"][0] > 0


@pytest.mark.parametrize("split", SPLITS)
def test_every_chunk_is_a_full_lz4_chunk(lyft: Path, split: str) -> None:
    for name in ARRAYS:
        folder = lyft / "scenes" / f"{split}.zarr" / name
        shape = json.loads((folder / ".zarray").read_text())["shape"][0]
        chunk_bytes = CHUNKS[name] * ITEMSIZES[name]
        files = sorted((p for p in folder.iterdir() if p.name != ".zarray"), key=lambda p: int(p.name))
        for i, path in enumerate(files):
            raw = path.read_bytes()
            assert numcodecs.blosc.cbuffer_complib(raw) == "LZ4"
            assert raw[2] & 0x1  # Blosc header flags: byte shuffle
            decoded = bytes(numcodecs.Blosc().decode(raw))
            assert len(decoded) == chunk_bytes
            rows_here = min(CHUNKS[name], shape - i * CHUNKS[name])
            assert decoded[rows_here * ITEMSIZES[name]:] == bytes(chunk_bytes - rows_here * ITEMSIZES[name])


@pytest.mark.parametrize("split", SPLITS)
def test_zarr_2_reads_what_numcodecs_reads(lyft: Path, tables, split: str) -> None:
    group = zarr.open_group(str(lyft / "scenes" / f"{split}.zarr"), mode="r")
    for name in ARRAYS:
        assert group[name][:].tobytes() == tables[split][name].tobytes()


@pytest.mark.parametrize("split", SPLITS)
def test_intervals_are_contiguous_and_half_open(tables, split: str) -> None:
    table = tables[split]
    for parent, field, child in (("scenes", "frame_index_interval", "frames"),
                                 ("frames", "agent_index_interval", "agents"),
                                 ("frames", "traffic_light_faces_index_interval", "traffic_light_faces")):
        intervals = table[parent][field]
        assert intervals[0, 0] == 0
        assert np.all(intervals[1:, 0] == intervals[:-1, 1])
        assert np.all(intervals[:, 1] >= intervals[:, 0])
        assert intervals[-1, 1] == len(table[child])


# --------------------------------------------------------------------------------------- scene content


@pytest.mark.parametrize("split", SPLITS)
def test_scenes_are_25_s_at_10_hz(tables, scene_spans, split: str) -> None:
    table = tables[split]
    for k, frames, _ in scene_slices(table):
        scene = table["scenes"][k]
        assert 248 <= len(frames) <= 250
        dt = np.diff(frames["timestamp"])
        assert np.all((dt >= 99_300_000) & (dt <= 99_800_000))
        assert scene["end_time"] - scene["start_time"] == 25_000_000_000
        assert scene["start_time"] == EPOCH_NS + round(scene_spans[split][k].start_s * 1e9)
        assert scene["start_time"] <= frames["timestamp"][0] and frames["timestamp"][-1] <= scene["end_time"]


def test_hosts_are_named_consistently(tables, scene_spans) -> None:
    names = defaultdict(set)
    for split in SPLITS:
        for scene, span in zip(tables[split]["scenes"], scene_spans[split], strict=True):
            assert scene["host"].startswith("host-a") and len(scene["host"]) == 9
            names[span.host].add(scene["host"])
    assert all(len(n) == 1 for n in names.values())
    assert len({next(iter(n)) for n in names.values()}) == len(names)


@pytest.mark.parametrize("split", SPLITS)
def test_ego_is_the_host(tables, scene_spans, sample_city: SimulatedCity, split: str) -> None:
    for k, frames, times in scene_slices(tables[split]):
        host = scene_spans[split][k].agent_index
        position, yaw, _, _ = sample_city.tracks.sample(times)
        rotation = frames["ego_rotation"]
        np.testing.assert_allclose(frames["ego_translation"][:, :2], position[:, host] + CITY_OFFSET_M,
                                   atol=1e-6)
        np.testing.assert_allclose(frames["ego_translation"][:, 2], 0.0)
        yaw_error = np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0]) - yaw[:, host]
        np.testing.assert_allclose(np.angle(np.exp(1j * yaw_error)), 0.0, atol=1e-9)
        np.testing.assert_allclose(rotation @ rotation.transpose(0, 2, 1),
                                   np.broadcast_to(np.eye(3), rotation.shape), atol=1e-12)
        np.testing.assert_allclose(rotation[:, 2], np.broadcast_to([0, 0, 1.0], (len(frames), 3)))


@pytest.mark.parametrize("split", SPLITS)
def test_agents_are_the_others_in_sensor_range(tables, scene_spans, sample_city: SimulatedCity,
                                                split: str) -> None:
    table, tracks = tables[split], sample_city.tracks
    for k, frames, times in scene_slices(table):
        host = scene_spans[split][k].agent_index
        position, yaw, velocity, present = tracks.sample(times)
        distance = np.linalg.norm(position - position[:, host:host + 1], axis=-1)
        (start, _), (_, end) = frames["agent_index_interval"][[0, -1]]
        rows = table["agents"][start:end]
        frame = np.repeat(np.arange(len(frames)), np.diff(frames["agent_index_interval"], axis=1)[:, 0])
        index = rows["track_id"].astype(np.int64) - 1
        reported = np.zeros_like(present)
        reported[frame, index] = True
        assert reported.sum() == len(rows)  # no agent twice in a frame
        assert not reported[:, host].any()
        assert np.all(present[frame, index]) and np.all(distance[frame, index] <= SENSOR_RADIUS_M + 1e-6)
        clearly_seen = present & (distance < SENSOR_RADIUS_M - 1e-6)
        clearly_seen[:, host] = False
        assert not (clearly_seen & ~reported).any()
        np.testing.assert_allclose(rows["centroid"], position[frame, index] + CITY_OFFSET_M, atol=1e-6)
        np.testing.assert_allclose(rows["velocity"], velocity[frame, index], rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(rows["extent"], tracks.extent[index])
        yaw_error = rows["yaw"].astype(np.float64) - yaw[frame, index]
        np.testing.assert_allclose(np.angle(np.exp(1j * yaw_error)), 0.0, atol=1e-6)
        assert np.all(np.abs(rows["yaw"]) <= np.pi + 1e-6)


@pytest.mark.parametrize("split", SPLITS)
def test_label_filter_keeps_real_agents_and_drops_unknowns(tables, sample_city: SimulatedCity,
                                                            split: str) -> None:
    agents = tables[split]["agents"]
    kind = sample_city.tracks.kind[agents["track_id"].astype(np.int64) - 1]
    probabilities = agents["label_probabilities"].astype(np.float64)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, atol=1e-5)
    assert np.all(probabilities >= 0)
    kept = probabilities[:, 3:16].sum(axis=1) > 0.5
    np.testing.assert_array_equal(kept, kind != AgentKind.UNKNOWN)
    label_of_kind = np.zeros(len(AgentKind), dtype=np.int64)
    label_of_kind[list(KIND_LABEL)] = list(KIND_LABEL.values())
    np.testing.assert_array_equal(probabilities.argmax(axis=1), label_of_kind[kind])
    assert np.all(probabilities[kind != AgentKind.UNKNOWN].max(axis=1) >= 0.8)
    assert kept.any() and (~kept).any()  # the sample exercises both sides of the filter


@pytest.mark.parametrize("split", SPLITS)
def test_traffic_light_faces_match_map_and_signals(tables, decoded_map, sample_city: SimulatedCity,
                                                   split: str) -> None:
    _, controls = decoded_map
    table = tables[split]
    lights = sample_city.road_map.traffic_lights
    assert len(table["traffic_light_faces"]) > 0
    for _, frames, times in scene_slices(table):
        states = sample_city.signal_state_at(times)
        for f, (start, end) in enumerate(frames["traffic_light_faces_index_interval"]):
            rows = table["traffic_light_faces"][start:end]
            ego = frames["ego_translation"][f, :2] - CITY_OFFSET_M
            distance = {i: np.linalg.norm(light.position - ego) for i, light in lights.items()}
            reported = set(rows["traffic_light_id"])
            assert all(distance[i] <= SENSOR_RADIUS_M + 1e-6 for i in reported)
            assert {i for i, d in distance.items() if d < SENSOR_RADIUS_M - 1e-6} <= reported
            for light_id in reported:
                mine = rows[rows["traffic_light_id"] == light_id]
                assert sorted(mine["face_id"]) == sorted(controls[light_id]["links"])
                assert controls[light_id]["kind"] == 29
                status = mine["traffic_light_face_status"].tolist()
                assert sorted(status) == [INACTIVE, INACTIVE, ACTIVE]
                active_face = controls[mine["face_id"][status.index(ACTIVE)]]
                signal = states[f, sample_city.signal_ids.index(light_id)]
                assert FACE_FIELDS[active_face["kind"]] == signal


# --------------------------------------------------------------------------------------- semantic map


def test_wire_walker_agrees_with_map_pb(lyft: Path, decoded_map) -> None:
    """map_pb (used by the reader) and the reference's field numbers read the same geometry."""
    lanes, controls = decoded_map
    fragment = map_pb.MapFragment.FromString((lyft / "semantic_map" / "semantic_map.pb").read_bytes())
    assert fragment.name and len(fragment.elements) == len(lanes) + len(controls)
    for element in fragment.elements:
        if element.element.WhichOneof("element") == "lane":
            boundary = element.element.lane.left_boundary
            expected = lanes[element.id.id.decode()]["left"]
            assert list(boundary.vertex_deltas_x_cm) == expected[:, 0].tolist()
            assert list(boundary.vertex_deltas_z_cm) == expected[:, 2].tolist()
            origin = element.element.lane.geo_frame.origin
            assert (origin.lat_e7, origin.lng_e7) == lanes[element.id.id.decode()]["origin"]


def test_lanes_round_trip_within_1_cm(decoded_map, world_to_ecef, sample_city: SimulatedCity) -> None:
    lanes, _ = decoded_map
    city_lanes = sample_city.road_map.lanes
    assert set(lanes) == set(city_lanes)
    for lane_id, lane in lanes.items():
        truth = city_lanes[lane_id]
        for side, polyline in (("left", truth.left_boundary), ("right", truth.right_boundary)):
            xyz = geo_to_city(lane[side], lane["origin"], world_to_ecef)
            assert np.abs(xyz[:, :2] - polyline).max() < 0.01, (lane_id, side)
            assert np.abs(xyz[:, 2]).max() < 0.01
        assert np.linalg.norm(geo_to_city(np.zeros((1, 3)), lane["origin"], world_to_ecef)[0, :2]
                              - truth.centerline[0]) < 0.02
        assert lane["ahead"] == list(truth.successors)
        assert lane["left_lane"] == ([truth.left_neighbour] if truth.left_neighbour else [])
        assert lane["right_lane"] == ([truth.right_neighbour] if truth.right_neighbour else [])
        assert lane["controls"] == ([truth.signal_id] if truth.signal_id else [])
        assert lane["parked"] == truth.can_have_parked_cars
        assert lane["turn"] == TURN_TYPES[truth.turn]


def test_crosswalks_and_lights_in_the_map(decoded_map, world_to_ecef, sample_city: SimulatedCity) -> None:
    _, controls = decoded_map
    road_map = sample_city.road_map
    for crosswalk_id, crosswalk in road_map.crosswalks.items():
        element = controls[crosswalk_id]
        assert element["kind"] == 16 and element["geometry"] == 4
        assert element["links"] == ([crosswalk.signal_id] if crosswalk.signal_id else [])
        xyz = geo_to_city(element["points"], element["origin"], world_to_ecef)
        assert np.abs(xyz[:, :2] - crosswalk.polygon).max() < 0.01
    for light_id, light in road_map.traffic_lights.items():
        element = controls[light_id]
        assert element["kind"] == 29 and len(element["links"]) == 3
        assert sorted(controls[face]["kind"] for face in element["links"]) == [11, 12, 13]
        for point_id in (light_id, *element["links"]):
            at = geo_to_city(np.zeros((1, 3)), controls[point_id]["origin"], world_to_ecef)[0, :2]
            assert np.linalg.norm(at - light.position) < 0.02
    assert len(controls) == len(road_map.crosswalks) + 4 * len(road_map.traffic_lights)


def test_world_frame_is_enu_in_palo_alto(world_to_ecef: np.ndarray) -> None:
    lat, lng = lyft_writer.WORLD_ORIGIN_LAT_LON
    assert abs(lat - 37.429) < 1e-3 and abs(lng + 122.154) < 1e-3
    np.testing.assert_allclose(world_to_ecef[:3, 3], oracle_enu_to_ecef(np.zeros(3), lat, lng), atol=1e-6)
    assert np.linalg.norm(world_to_ecef[:3, 3] - REAL_WORLD_TO_ECEF_T) < 300.0
    axes = oracle_enu_to_ecef(np.eye(3), lat, lng) - oracle_enu_to_ecef(np.zeros(3), lat, lng)
    np.testing.assert_allclose(world_to_ecef[:3, :3], axes.T, atol=1e-9)
    np.testing.assert_array_equal(world_to_ecef[3], [0, 0, 0, 1])


@settings(max_examples=60, deadline=None)
@given(lat=st.floats(-89.0, 89.0), lng=st.floats(-180.0, 180.0), height=st.floats(-500.0, 9000.0),
       enu=st.lists(st.floats(-3000.0, 3000.0), min_size=3, max_size=3))
def test_geo_matches_the_oracle(lat: float, lng: float, height: float, enu: list[float]) -> None:
    ecef = oracle_enu_to_ecef(np.array(enu), lat, lng)
    np.testing.assert_allclose(geo.enu_to_ecef(np.array(enu), lat, lng), ecef, atol=1e-6)
    np.testing.assert_allclose(geo.ecef_to_enu(ecef, lat, lng), enu, atol=1e-6)
    up = oracle_enu_to_ecef(np.array([0.0, 0.0, height]), lat, lng)
    back_lat, back_lng, back_height = geo.ecef_to_geodetic(up)
    assert abs(back_lat - lat) < 1e-9 and abs(back_height - height) < 1e-5
    assert abs(np.angle(np.exp(1j * np.radians(back_lng - lng)))) < 1e-9


# ------------------------------------------------------------------------------------- writer behaviour


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_city_gives_identical_bytes(tmp_path: Path, lyft: Path, sample_city: SimulatedCity) -> None:
    write_lyft(sample_city, tmp_path / "a", 2, 1)
    write_lyft(sample_city, tmp_path / "b", 2, 1)
    first, second = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert first == second
    assert not [name for name in first if Path(name).name.endswith(".tmp")]
    for name in ("semantic_map/semantic_map.pb", "meta.json"):
        assert first[name] == (lyft / name).read_bytes()


def test_bad_requests_fail_clearly(tmp_path: Path, sample_city: SimulatedCity) -> None:
    with pytest.raises(ValueError, match="at least one train scene"):
        write_lyft(sample_city, tmp_path, 0, 1)
    with pytest.raises(ValueError, match="negative"):
        write_lyft(sample_city, tmp_path, 1, -1)
    with pytest.raises(ValueError, match="too short"):
        write_lyft(sample_city, tmp_path, 10_000, 1)
    assert not list(tmp_path.iterdir())


def test_no_validate_scenes_means_no_validate_zarr(tmp_path: Path, sample_city: SimulatedCity) -> None:
    write_lyft(sample_city, tmp_path, 1, 1)
    write_lyft(sample_city, tmp_path, 1, 0)
    assert sorted(p.name for p in (tmp_path / "scenes").iterdir()) == ["train.zarr"]
    assert len(read_array(tmp_path / "scenes" / "train.zarr" / "scenes")) == 1


def test_a_failed_write_leaves_nothing_finished(tmp_path: Path, sample_city: SimulatedCity,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    def crash(path: Path, tables: dict) -> None:
        (path / "partial").mkdir(parents=True)
        raise RuntimeError("killed")

    monkeypatch.setattr(lyft_writer, "_write_zarr", crash)
    with pytest.raises(RuntimeError):
        write_lyft(sample_city, tmp_path, 1, 1)
    assert sorted(p.name for p in (tmp_path / "scenes").iterdir()) == []
    assert not (tmp_path / "meta.json").exists()

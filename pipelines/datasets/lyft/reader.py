"""Read a Lyft Level 5 zarr scene by scene, in chunk-aligned blocks, into ``SceneRecord``s.

Nothing loads a whole array: a *block* is the scenes whose first frame lies in one frames chunk, and it is
read as three contiguous slices (frames, agents, traffic-light faces). zarr-python 2.18 is required: zarr 3
cannot open the structured dtypes with sub-array fields.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from core.scene import Category, SceneRecord, finite_difference_velocity
from pipelines.datasets.adapter import SceneError
from pipelines.datasets.lyft import schema
from pipelines.datasets.lyft.semantic_map import LyftMap, lane_light_rows

_CATEGORY_OF_LABEL = np.full(len(schema.PERCEPTION_LABELS), -1, np.int8)
for _name, _cat in {"CAR": Category.VEHICLE, "VAN": Category.VEHICLE, "TRAM": Category.VEHICLE,
                    "BUS": Category.VEHICLE, "TRUCK": Category.VEHICLE, "EMERGENCY_VEHICLE": Category.VEHICLE,
                    "OTHER_VEHICLE": Category.VEHICLE, "BICYCLE": Category.CYCLIST,
                    "MOTORCYCLE": Category.CYCLIST, "CYCLIST": Category.CYCLIST, "MOTORCYCLIST": Category.CYCLIST,
                    "PEDESTRIAN": Category.PEDESTRIAN, "ANIMAL": Category.PEDESTRIAN}.items():
    _CATEGORY_OF_LABEL[schema.PERCEPTION_LABELS.index(f"PERCEPTION_LABEL_{_name}")] = _cat
_ACTIVE = schema.TL_FACE_LABELS.index("ACTIVE")


def read_world_to_ecef(meta_path: Path) -> np.ndarray:
    try:
        matrix = np.array(json.loads(Path(meta_path).read_text())["world_to_ecef"], dtype=np.float64)
    except (OSError, ValueError, KeyError) as err:
        raise ValueError(f"{meta_path}: cannot read world_to_ecef ({type(err).__name__}: {err})") from None
    if matrix.shape != (4, 4):
        raise ValueError(f"{meta_path}: world_to_ecef must be 4x4, got {matrix.shape}")
    return matrix


BLOSC_HEADER_BYTES = 16  # c-blosc 1: version, versionlz, flags, typesize, then nbytes, blocksize, cbytes (uint32 LE)


class _CheckedBloscStore(zarr.storage.DirectoryStore):
    """A directory store that refuses a Blosc chunk whose length is not the one its header states.

    c-blosc trusts the header: decompressing a truncated chunk reads past the buffer and can crash the process
    (a segfault, seen on a chunk cut to 100 bytes) instead of raising, so a damaged release would take the whole
    conversion down rather than lose the scenes touching the chunk. Metadata keys (``.zarray``, ...) pass."""

    def __getitem__(self, key: str) -> bytes:
        value = super().__getitem__(key)
        if key.rsplit("/", 1)[-1].startswith("."):
            return value
        if len(value) < BLOSC_HEADER_BYTES:
            raise ValueError(f"chunk {key}: {len(value)} bytes, shorter than a Blosc header")
        stated = int.from_bytes(value[12:16], "little")
        if stated != len(value):
            raise ValueError(f"chunk {key}: {len(value)} bytes where its Blosc header says {stated} (truncated "
                             "or corrupt)")
        return value


@dataclass
class LyftZarr:
    """An opened zarr with its dtypes checked against l5kit's."""

    path: Path
    group: zarr.hierarchy.Group

    @classmethod
    def open(cls, path: Path) -> LyftZarr:
        path = Path(path)
        if not path.is_dir():
            raise ValueError(f"{path}: no such zarr directory")
        try:
            group = zarr.open_group(_CheckedBloscStore(str(path)), mode="r")
        except Exception as err:  # zarr raises several types for a broken store
            raise ValueError(f"{path}: not a zarr group ({type(err).__name__})") from None
        for name, dtype in schema.DTYPES.items():
            if name not in group:
                raise ValueError(f"{path}: missing array '{name}'")
            if group[name].dtype != dtype:
                raise ValueError(f"{path}: array '{name}' has dtype {group[name].dtype}, expected l5kit's {dtype}")
            codec = getattr(group[name].compressor, "codec_id", None)
            if codec != "blosc":  # the chunk check above reads Blosc headers; l5kit's zarrs are all Blosc
                raise ValueError(f"{path}: array '{name}' is compressed with {codec!r}, expected l5kit's blosc")
        return cls(path, group)

    def blocks(self) -> list[tuple[int, int]]:
        """Half-open scene ranges, one per frames chunk their first frames fall in."""
        scenes = self.group[schema.SCENES]
        if scenes.shape[0] == 0:
            return []
        try:
            first_frames = scenes.get_basic_selection(slice(None), fields="frame_index_interval")[:, 0]
        except Exception as err:  # noqa: BLE001 - a corrupt chunk: zarr and its codecs raise several types
            raise ValueError(f"{self.path}: unreadable scenes array ({type(err).__name__}: {err})"[:300]) from None
        chunk = self.group[schema.FRAMES].chunks[0]
        keys = first_frames // chunk
        edges = np.flatnonzero(np.diff(keys)) + 1
        bounds = np.concatenate([[0], edges, [len(keys)]])
        return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def read_block(store: LyftZarr, scene_range: tuple[int, int], lyft_map: LyftMap, split: str,
               label_threshold: float, min_frames: int) -> tuple[list[SceneRecord], list[tuple[str, str]]]:
    """Scenes of one block, and (scene id, reason) for those that cannot be converted.

    The block is read in one go; if that fails (a corrupt chunk), scenes are retried one by one so only
    the ones touching the bad chunk are lost.
    """
    try:
        raw = _read_rows(store, *scene_range)
    except Exception:  # noqa: BLE001 - any decoding failure: isolate it scene by scene
        raw = None
    records, skipped = [], []
    for index in range(*scene_range):
        scene_id = f"{split}/{index:06d}"
        try:
            rows = raw if raw is not None else _read_rows(store, index, index + 1)
            records.append(_scene(rows, index, scene_id, lyft_map, store.path, label_threshold, min_frames))
        except SceneError as err:
            skipped.append((scene_id, str(err)))
        except Exception as err:  # noqa: BLE001 - corrupt chunk: record and go on
            skipped.append((scene_id, f"{store.path}: unreadable data ({type(err).__name__}: {err})"[:300]))
    return records, skipped


@dataclass
class _Rows:
    scene0: int
    scenes: np.ndarray
    frame0: int
    frames: np.ndarray
    agent0: int
    agents: np.ndarray
    face0: int
    faces: np.ndarray


def _read_rows(store: LyftZarr, s0: int, s1: int) -> _Rows:
    g = store.group
    scenes = g[schema.SCENES][s0:s1]
    f0, f1 = int(scenes["frame_index_interval"][0, 0]), int(scenes["frame_index_interval"][-1, 1])
    if f1 < f0 or f1 > g[schema.FRAMES].shape[0]:
        raise SceneError(f"{store.path}: scene frame interval [{f0}, {f1}) outside the frames array")
    frames = g[schema.FRAMES][f0:f1]
    if len(frames) == 0:
        return _Rows(s0, scenes, f0, frames, 0, g[schema.AGENTS][0:0], 0, g[schema.TL_FACES][0:0])
    a0, a1 = int(frames["agent_index_interval"][0, 0]), int(frames["agent_index_interval"][-1, 1])
    t0, t1 = (int(frames["traffic_light_faces_index_interval"][0, 0]),
              int(frames["traffic_light_faces_index_interval"][-1, 1]))
    return _Rows(s0, scenes, f0, frames, a0, g[schema.AGENTS][a0:a1], t0, g[schema.TL_FACES][t0:t1])


def _scene(rows: _Rows, index: int, scene_id: str, lyft_map: LyftMap, path: Path, label_threshold: float,
           min_frames: int) -> SceneRecord:
    scene = rows.scenes[index - rows.scene0]
    f0, f1 = (int(x) - rows.frame0 for x in scene["frame_index_interval"])
    frames = rows.frames[f0:f1]
    if len(frames) < min_frames:
        raise SceneError(f"{path}: scene {index} has {len(frames)} frames, fewer than history + future "
                         f"({min_frames})")
    xyz, rot = frames["ego_translation"], frames["ego_rotation"]
    if not (np.isfinite(xyz).all() and np.isfinite(rot).all()):
        raise SceneError(f"{path}: scene {index} has NaN or inf ego poses")
    a_int = frames["agent_index_interval"] - rows.agent0
    agents = rows.agents[a_int[0, 0]:a_int[-1, 1]]
    counts = a_int[:, 1] - a_int[:, 0]
    agent_frame = np.repeat(np.arange(len(frames), dtype=np.int32), counts)
    probs = agents["label_probabilities"]
    keep = probs[:, schema.REAL_AGENT_LABELS].sum(axis=1) > label_threshold
    keep &= np.isfinite(agents["centroid"]).all(axis=1) & np.isfinite(agents["yaw"])
    agents, agent_frame = agents[keep], agent_frame[keep]
    timestamps = frames["timestamp"].astype(np.int64)
    track = agents["track_id"].astype(np.int64)
    category = _CATEGORY_OF_LABEL[np.argmax(probs[keep][:, schema.REAL_AGENT_LABELS], axis=1) + 3]
    t_int = frames["traffic_light_faces_index_interval"] - rows.face0
    faces = rows.faces[t_int[0, 0]:t_int[-1, 1]]
    face_frame = np.repeat(np.arange(len(frames), dtype=np.int32), t_int[:, 1] - t_int[:, 0])
    active = faces["traffic_light_face_status"][:, _ACTIVE] > 0.5
    light_frame, light_lane, light_state = lane_light_rows(lyft_map, face_frame[active], faces["face_id"][active])
    return SceneRecord(
        scene_id=scene_id,
        map_id=lyft_map.record.map_id,
        source=str(path),
        timestamp_ns=timestamps,
        ego_xy=xyz[:, :2].astype(np.float64),
        ego_yaw=np.arctan2(rot[:, 1, 0], rot[:, 0, 0]),
        agent_frame=agent_frame,
        agent_track=track,
        agent_xy=agents["centroid"].astype(np.float64),
        agent_yaw=agents["yaw"].astype(np.float32),
        agent_velocity=finite_difference_velocity(agent_frame, track, agents["centroid"], timestamps),
        agent_extent=agents["extent"][:, :2].astype(np.float32),
        agent_category=category,
        light_frame=light_frame,
        light_lane=light_lane,
        light_state=light_state,
    )

"""The Lyft Level 5 zarr schema as l5kit 1.5 defines it: one source for the sample writer and the reader.

Values follow /work/shared/reference/lyft-l5kit-format.md; any change here breaks compatibility with the
real release, so there is nothing to configure.
"""

from __future__ import annotations

import numpy as np
from numcodecs import Blosc

FORMAT_VERSION = 2

SCENE_DTYPE = np.dtype([
    ("frame_index_interval", np.int64, (2,)),
    ("host", "<U16"),
    ("start_time", np.int64),
    ("end_time", np.int64),
])
FRAME_DTYPE = np.dtype([
    ("timestamp", np.int64),
    ("agent_index_interval", np.int64, (2,)),
    ("traffic_light_faces_index_interval", np.int64, (2,)),
    ("ego_translation", np.float64, (3,)),
    ("ego_rotation", np.float64, (3, 3)),
])
AGENT_DTYPE = np.dtype([
    ("centroid", np.float64, (2,)),
    ("extent", np.float32, (3,)),
    ("yaw", np.float32),
    ("velocity", np.float32, (2,)),
    ("track_id", np.uint64),
    ("label_probabilities", np.float32, (17,)),
])
TL_FACE_DTYPE = np.dtype([
    ("face_id", "<U16"),
    ("traffic_light_id", "<U16"),
    ("traffic_light_face_status", np.float32, (3,)),
])

# Index in ``label_probabilities`` = position in this list.
PERCEPTION_LABELS = [
    "PERCEPTION_LABEL_NOT_SET",
    "PERCEPTION_LABEL_UNKNOWN",
    "PERCEPTION_LABEL_DONTCARE",
    "PERCEPTION_LABEL_CAR",
    "PERCEPTION_LABEL_VAN",
    "PERCEPTION_LABEL_TRAM",
    "PERCEPTION_LABEL_BUS",
    "PERCEPTION_LABEL_TRUCK",
    "PERCEPTION_LABEL_EMERGENCY_VEHICLE",
    "PERCEPTION_LABEL_OTHER_VEHICLE",
    "PERCEPTION_LABEL_BICYCLE",
    "PERCEPTION_LABEL_MOTORCYCLE",
    "PERCEPTION_LABEL_CYCLIST",
    "PERCEPTION_LABEL_MOTORCYCLIST",
    "PERCEPTION_LABEL_PEDESTRIAN",
    "PERCEPTION_LABEL_ANIMAL",
    "AVRESEARCH_LABEL_DONTCARE",
]
# l5kit's standard agent filter: keep an agent whose probability mass over these labels exceeds the threshold.
REAL_AGENT_LABELS = slice(3, 16)
AGENT_LABEL_THRESHOLD = 0.5

# ``traffic_light_face_status`` is one-hot over these.
TL_FACE_LABELS = ["ACTIVE", "INACTIVE", "UNKNOWN"]

SCENES, FRAMES, AGENTS, TL_FACES = "scenes", "frames", "agents", "traffic_light_faces"
DTYPES = {SCENES: SCENE_DTYPE, FRAMES: FRAME_DTYPE, AGENTS: AGENT_DTYPE, TL_FACES: TL_FACE_DTYPE}
CHUNK_ROWS = {SCENES: 10_000, FRAMES: 10_000, AGENTS: 20_000, TL_FACES: 10_000}

COMPRESSOR = Blosc(cname="lz4", clevel=5, shuffle=Blosc.SHUFFLE, blocksize=0)

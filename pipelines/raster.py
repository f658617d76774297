"""The bird's-eye raster of one frame (Raster-perturb's input; l5kit's semantic rasteriser, ``py_semantic``).

A square image of ``size_px`` pixels at ``pixel_m`` metres per pixel in the sample frame (origin, heading) the
vector features use: the frame's origin at ``ego_center`` of the image (x from the left, y from the top, l5kit's
convention), its x-axis pointing right and its y-axis (left of the ego) up, as l5kit's ``set_origin_to_bottom``.
Channels, each binary (uint8 0 / 1):

- agents: one channel per drawn frame (the current one first, then ``history_frames`` older ones,
  ``history_stride`` stored frames apart): the boxes of every agent present in that frame;
- ego: its box at the current frame, and (``ego_history``, l5kit's ``render_ego_history``) one channel per older
  frame as for the agents;
- map: the drivable area (every lane's polygon: its left boundary and its reversed right boundary), the lane
  centre lines by the state of their light (``lanes``: no light or an unknown state; ``lanes_green``,
  ``lanes_yellow``, ``lanes_red``), the crosswalks (filled rings).

Polygons are filled by pixel centre (a pixel is lit when its centre lies inside, even-odd rule, half-open at the
edges) with a vectorised scanline filler; lines light every pixel a dense sampling of the segment passes through.
Training (``build_sample``) and closed loop (``build_step``) reach it through ``pipelines.features.frame_features``,
so both see the same image of the same state.
"""

from __future__ import annotations

import numpy as np

from core.contract import MAP_CHANNELS, RasterConfig
from core.geometry import to_frames
from core.scene import SceneArrays
from modules.metrics.boxes import box_corners_np

LINE_STEP_PX = 0.5  # the spacing of the points sampled along a centre-line segment


def to_pixels(points: np.ndarray, origin: np.ndarray, heading: float, cfg: RasterConfig) -> np.ndarray:
    """World points (..., 2) as continuous image coordinates (..., 2): u (column) from the left, v (row) from the
    top; pixel (r, c) spans u in [c, c + 1), v in [r, r + 1)."""
    local = to_frames(points.reshape(1, -1, 2), np.asarray(origin, np.float64)[None], np.array([heading]))[0]
    u = cfg.ego_center[0] * cfg.size_px + local[:, 0] / cfg.pixel_m
    v = cfg.ego_center[1] * cfg.size_px - local[:, 1] / cfg.pixel_m
    return np.stack([u, v], axis=-1).reshape(points.shape)


def fill_polygons(polygons: np.ndarray, layers: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """bool ``shape`` (L, H, W): layer l lit where a pixel centre lies inside any polygon (N, V, 2) of that layer
    (``layers`` (N,)), in image coordinates; even-odd inside each polygon, the union over polygons.

    Scanline on pixel-centre rows: every edge's crossings of the rows it spans (half-open in v, so a closed ring
    crosses each row an even number of times), sorted per (polygon, row), paired into spans, the spans' pixel
    centres counted into a difference image."""
    n_layers, height, width = shape
    if len(polygons) == 0:
        return np.zeros(shape, bool)
    n, vertices = polygons.shape[:2]
    a = polygons.reshape(-1, 2)
    b = np.roll(polygons, -1, axis=1).reshape(-1, 2)
    owner = np.repeat(np.arange(n), vertices)
    lo, hi = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
    first = np.clip(np.ceil(lo - 0.5), 0, height).astype(np.int64)  # rows whose centre r + 0.5 is in [lo, hi)
    last = np.clip(np.ceil(hi - 0.5), 0, height).astype(np.int64)
    counts = last - first
    edge = np.repeat(np.arange(len(a)), counts)
    row = first[edge] + np.arange(len(edge)) - np.repeat(np.cumsum(counts) - counts, counts)
    pa, pb = a[edge], b[edge]
    u = pa[:, 0] + (row + 0.5 - pa[:, 1]) * (pb[:, 0] - pa[:, 0]) / (pb[:, 1] - pa[:, 1])
    key = owner[edge] * height + row
    order = np.lexsort((u, key))
    key, u, row, poly = key[order], u[order], row[order], owner[edge][order]
    index = np.arange(len(key))
    group_start = np.maximum.accumulate(np.where(np.r_[True, key[1:] != key[:-1]], index, 0))
    start = index[(index - group_start) % 2 == 0]
    c0 = np.clip(np.ceil(u[start] - 0.5), 0, width).astype(np.int64)  # columns whose centre is in [u0, u1)
    c1 = np.clip(np.ceil(u[start + 1] - 0.5), 0, width).astype(np.int64)
    keep = c1 > c0
    lines, line = np.unique((layers[poly[start]] * height + row[start])[keep], return_inverse=True)
    base = line * (width + 1)  # only the image rows some span touches are counted and summed
    size = len(lines) * (width + 1)
    diff = np.bincount(base + c0[keep], minlength=size) - np.bincount(base + c1[keep], minlength=size)
    out = np.zeros((n_layers * height, width), bool)
    out[lines] = np.cumsum(diff.reshape(len(lines), width + 1), axis=-1)[:, :width] > 0
    return out.reshape(shape)


def draw_polylines(lines: np.ndarray, layers: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """bool ``shape`` (L, H, W): every pixel that the polylines (N, P, 2) of each layer (``layers`` (N,)) pass
    through, sampled every ``LINE_STEP_PX`` along each segment (both ends included)."""
    out = np.zeros(shape, bool)
    if len(lines) == 0:
        return out
    a, b = lines[:, :-1].reshape(-1, 2), lines[:, 1:].reshape(-1, 2)
    owner = np.repeat(np.arange(len(lines)), lines.shape[1] - 1)
    samples = np.ceil(np.linalg.norm(b - a, axis=1) / LINE_STEP_PX).astype(np.int64) + 1
    segment = np.repeat(np.arange(len(a)), samples)
    j = np.arange(len(segment)) - np.repeat(np.cumsum(samples) - samples, samples)
    share = (j / np.maximum(samples[segment] - 1, 1))[:, None]
    points = a[segment] + share * (b[segment] - a[segment])
    col, row = np.floor(points[:, 0]).astype(np.int64), np.floor(points[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < shape[2]) & (row >= 0) & (row < shape[1])
    out[layers[owner[segment]][inside], row[inside], col[inside]] = True
    return out


def _in_view(points: np.ndarray, size: int) -> np.ndarray:
    """(N,) whether the bounding box of each polygon or polyline (N, P, 2) in image coordinates meets the image."""
    lo, hi = points.min(axis=1), points.max(axis=1)
    return (hi >= 0).all(axis=1) & (lo <= size).all(axis=1)


def _box_layers(scene: SceneArrays, t: int, origin: np.ndarray, heading: float,
                cfg: RasterConfig) -> np.ndarray:
    """bool (agents + ego channels, H, W): the agents' boxes per drawn frame, then the ego's."""
    drawn = t - cfg.history_stride * np.arange(cfg.history_frames + 1)  # current first
    k = np.flatnonzero(drawn >= 0)  # the drawn frames inside the scene
    f = drawn[k]
    rows = scene.slot[f]  # (frames, K)
    layer, track = np.nonzero(rows >= 0)
    obs = rows[layer, track]
    xy = scene.agent_xy[obs]
    agents = box_corners_np(xy[:, 0], xy[:, 1], scene.agent_yaw[obs].astype(np.float64),
                            scene.agent_extent[obs, 0], scene.agent_extent[obs, 1])
    ego_k = k[: cfg.ego_channels]
    ego_frames = f[: cfg.ego_channels]
    yaw = scene.ego_yaw[ego_frames].astype(np.float64)
    centre = scene.ego_xy[ego_frames] + cfg.ego_centre_offset * np.column_stack([np.cos(yaw), np.sin(yaw)])
    ones = np.ones(len(ego_frames))
    ego = box_corners_np(centre[:, 0], centre[:, 1], yaw, cfg.ego_length * ones, cfg.ego_width * ones)
    boxes = to_pixels(np.concatenate([agents, ego]), origin, heading, cfg)
    layers = np.concatenate([k[layer], cfg.history_frames + 1 + ego_k])
    seen = _in_view(boxes, cfg.size_px)
    channels = cfg.history_frames + 1 + cfg.ego_channels
    return fill_polygons(boxes[seen], layers[seen], (channels, cfg.size_px, cfg.size_px))


def _map_layers(scene: SceneArrays, t: int, origin: np.ndarray, heading: float, cfg: RasterConfig) -> np.ndarray:
    """bool (map channels, H, W): drivable area, centre lines by light state, crosswalks."""
    size = cfg.size_px
    shape = (len(MAP_CHANNELS), size, size)
    count, points = scene.lanes.shape[:2]
    lanes = to_pixels(scene.lanes.reshape(count, points * 3, 2), origin, heading, cfg).reshape(scene.lanes.shape)
    seen = np.flatnonzero(_in_view(lanes.reshape(count, points * 3, 2), size))
    lanes = lanes[seen]
    area = np.concatenate([lanes[:, :, 2:4], lanes[:, ::-1, 4:6]], axis=1)  # left, then right reversed
    light = scene.light_onehot[t][seen]
    line_layer = np.select([light[:, 0] > 0, light[:, 1] > 0, light[:, 2] > 0], [2, 3, 4], 1)  # MAP_CHANNELS
    crosswalks = to_pixels(scene.crosswalks, origin, heading, cfg)
    crosswalks = crosswalks[_in_view(crosswalks, size)]
    out = draw_polylines(lanes[:, :, 0:2], line_layer, shape)
    out[0] = fill_polygons(area, np.zeros(len(area), np.int64), (1, size, size))[0]
    out[MAP_CHANNELS.index("crosswalks")] = fill_polygons(crosswalks, np.zeros(len(crosswalks), np.int64),
                                                          (1, size, size))[0]
    return out


def rasterise(scene: SceneArrays, t: int, origin: np.ndarray, heading: float, cfg: RasterConfig) -> np.ndarray:
    """uint8 (C, H, W) 0 / 1: the raster of frame ``t`` of ``scene`` in the frame (origin (2,), heading), channels
    as ``cfg.channel_names``."""
    return np.concatenate([_box_layers(scene, t, origin, heading, cfg),
                           _map_layers(scene, t, origin, heading, cfg)]).astype(np.uint8)


# l5kit-like colours of the figure (RGB): drawn in this order, later over earlier.
FIGURE_COLOURS = {"drivable": (60, 60, 72), "crosswalks": (255, 117, 69), "lanes": (255, 217, 82),
                  "lanes_green": (0, 255, 0), "lanes_yellow": (255, 255, 0), "lanes_red": (255, 0, 0),
                  "agents": (0, 140, 255), "ego": (0, 255, 140)}


def raster_image(raster: np.ndarray, cfg: RasterConfig) -> np.ndarray:
    """uint8 (H, W, 3): a raster's channels painted in one picture (for the docs and renders): the map, then the
    agents' and the ego's boxes, older frames fainter."""
    names = cfg.channel_names
    image = np.full(raster.shape[1:] + (3,), 255, np.uint8)
    for name, colour in FIGURE_COLOURS.items():
        for index in [i for i, n in enumerate(names) if n == name or n.startswith(f"{name}_t-")][::-1]:
            age = names[index].rsplit("-", 1)[-1] if "_t-" in names[index] else "0"
            fade = 1.0 / (1 + int(age))
            lit = raster[index] > 0
            image[lit] = (fade * np.array(colour) + (1 - fade) * image[lit]).astype(np.uint8)
    return image

"""Hand-built nuPlan metric situations: straight lanes as shapely boxes, ego traces from centre positions, objects."""

from __future__ import annotations

import numpy as np
from shapely.geometry import LineString, box

from modules.metrics.nuplan.trace import EgoTrace, MapLane, ObjectTrace, ShapelyMap

LENGTH, WIDTH, REAR_TO_CENTER = 4.0, 2.0, 1.0  # a round-numbered ego footprint
DT = 0.1


def lane(lane_id: str, x0: float, x1: float, y0: float, y1: float, roadblock: str | None = None,
         speed_limit: float | None = None, outgoing: tuple[str, ...] = (), connector: bool = False) -> MapLane:
    """A rectangular lane from x0 to x1 (driving direction +x) between y0 and y1, its baseline in the middle."""
    mid = (y0 + y1) / 2
    return MapLane(lane_id, box(x0, y0, x1, y1), LineString([(x0, mid), (x1, mid)]), roadblock or f"rb_{lane_id}",
                   speed_limit, outgoing, connector)


def ego_trace(x, y=0.0, yaw=0.0, speed=None, accel=0.0, lat_accel=0.0, yaw_rate=None, yaw_acceleration=None,
              rear_to_center: float = REAR_TO_CENTER) -> EgoTrace:
    """An ego trace from centre positions x [T] (y, yaw scalars or [T]) at 10 Hz; speed defaults to the centre's
    finite-difference speed (constant for evenly spaced x)."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    y = np.broadcast_to(np.asarray(y, dtype=np.float64), (n,))
    yaw = np.broadcast_to(np.asarray(yaw, dtype=np.float64), (n,))
    if speed is None:
        speed = np.abs(np.gradient(x, DT)) if n > 1 else np.zeros(n)
    speed = np.broadcast_to(np.asarray(speed, dtype=np.float64), (n,))
    vel = np.stack([speed, np.zeros(n)], axis=1)
    acc = np.stack([np.broadcast_to(accel, (n,)), np.broadcast_to(lat_accel, (n,))], axis=1).astype(np.float64)
    center = np.stack([x, y, yaw], axis=1)
    rates = {}
    rates["yaw_rate"] = np.zeros(n) if yaw_rate is None else np.broadcast_to(np.asarray(yaw_rate, float), (n,))
    rates["yaw_acceleration"] = (np.zeros(n) if yaw_acceleration is None
                                 else np.broadcast_to(np.asarray(yaw_acceleration, float), (n,)))
    return EgoTrace.from_center(np.arange(n) * DT, center, vel, acc, LENGTH, WIDTH, rear_to_center, **rates)


def objects(tracks: list[dict]) -> ObjectTrace:
    """Objects from per-track dicts: ``boxes`` [T, 5], ``velocity`` [T, 2] (or [2]), ``category``, ``id``."""
    boxes = np.stack([np.asarray(t["boxes"], dtype=np.float64) for t in tracks], axis=1)
    n = boxes.shape[0]
    vel = np.stack([np.broadcast_to(np.asarray(t.get("velocity", (0.0, 0.0)), float), (n, 2)) for t in tracks],
                   axis=1)
    return ObjectTrace(boxes, vel, np.ones(boxes.shape[:2], bool), [t["id"] for t in tracks],
                       [t["category"] for t in tracks])


def moving_box(x0: float, y0: float, vx: float, vy: float, n: int, yaw: float = 0.0, length: float = 4.0,
               width: float = 2.0) -> np.ndarray:
    """[n, 5] a box moving at constant velocity (vx, vy) m/s from (x0, y0) at 10 Hz."""
    t = np.arange(n) * DT
    return np.stack([x0 + vx * t, y0 + vy * t, np.full(n, yaw), np.full(n, length), np.full(n, width)], axis=1)


def two_lane_map(**kw) -> ShapelyMap:
    """Lane A (y in [-2, 2]) and lane B (y in [2, 6]) side by side from x = -100 to 200, one roadblock, unconnected."""
    return ShapelyMap([lane("A", -100, 200, -2, 2, roadblock="R", **kw), lane("B", -100, 200, 2, 6, roadblock="R",
                                                                              **kw)])

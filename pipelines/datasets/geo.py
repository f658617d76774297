"""WGS84 geodetic <-> ECEF <-> local ENU conversions (vectorised numpy).

Lyft stores map geometry in per-element east-north-up frames anchored at a lat/lng and agent poses in a
metric world frame tied to ECEF by ``world_to_ecef``; both directions of the chain are needed, by the sample
writer and by the reader. Angles are degrees at the interface, heights metres.
"""

from __future__ import annotations

import numpy as np

WGS84_A = 6378137.0  # semi-major axis (m)
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_B = WGS84_A * (1.0 - WGS84_F)  # semi-minor axis (m)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared


def geodetic_to_ecef(lat_deg: np.ndarray | float, lon_deg: np.ndarray | float,
                     height_m: np.ndarray | float = 0.0) -> np.ndarray:
    """ECEF (..., 3) of geodetic coordinates: the prime-vertical radius formula."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    height_m = np.asarray(height_m, dtype=np.float64)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([(n + height_m) * np.cos(lat) * np.cos(lon),
                     (n + height_m) * np.cos(lat) * np.sin(lon),
                     (n * (1.0 - WGS84_E2) + height_m) * np.sin(lat)], axis=-1)


def ecef_to_geodetic(ecef: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat_deg, lon_deg, height_m) of ECEF points (..., 3): Heikkinen's closed form (exact, no iteration)."""
    ecef = np.asarray(ecef, dtype=np.float64)
    x, y, z = ecef[..., 0], ecef[..., 1], ecef[..., 2]
    a2, b2, e4 = WGS84_A ** 2, WGS84_B ** 2, WGS84_E2 ** 2
    p = np.hypot(x, y)
    f = 54.0 * b2 * z ** 2
    g = p ** 2 + (1.0 - WGS84_E2) * z ** 2 - WGS84_E2 * (a2 - b2)
    c = e4 * f * p ** 2 / g ** 3
    s = np.cbrt(1.0 + c + np.sqrt(c ** 2 + 2.0 * c))
    k = s + 1.0 + 1.0 / s
    pk = f / (3.0 * k ** 2 * g ** 2)
    q = np.sqrt(1.0 + 2.0 * e4 * pk)
    r0 = (-pk * WGS84_E2 * p / (1.0 + q)
          + np.sqrt(0.5 * a2 * (1.0 + 1.0 / q) - pk * (1.0 - WGS84_E2) * z ** 2 / (q * (1.0 + q))
                    - 0.5 * pk * p ** 2))
    u = np.hypot(p - WGS84_E2 * r0, z)
    v = np.sqrt((p - WGS84_E2 * r0) ** 2 + (1.0 - WGS84_E2) * z ** 2)
    z0 = b2 * z / (WGS84_A * v)
    height = u * (1.0 - b2 / (WGS84_A * v))
    lat = np.arctan2(z + WGS84_EP2 * z0, p)
    lon = np.arctan2(y, x)
    return np.degrees(lat), np.degrees(lon), height


def enu_axes(lat_deg: float, lon_deg: float) -> np.ndarray:
    """3x3 matrix whose rows are the east, north and up unit vectors (in ECEF) at a geodetic point."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    return np.array([[-np.sin(lon), np.cos(lon), 0.0],
                     [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)],
                     [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)]])


def enu_to_ecef(enu: np.ndarray, lat_deg: float, lon_deg: float, height_m: float = 0.0) -> np.ndarray:
    """ECEF (..., 3) of points (..., 3) given in the ENU frame at (lat, lon, height)."""
    return geodetic_to_ecef(lat_deg, lon_deg, height_m) + np.asarray(enu, dtype=np.float64) @ enu_axes(
        lat_deg, lon_deg)


def ecef_to_enu(ecef: np.ndarray, lat_deg: float, lon_deg: float, height_m: float = 0.0) -> np.ndarray:
    """Points (..., 3) in the ENU frame at (lat, lon, height) of ECEF points (..., 3)."""
    offset = np.asarray(ecef, dtype=np.float64) - geodetic_to_ecef(lat_deg, lon_deg, height_m)
    return offset @ enu_axes(lat_deg, lon_deg).T


def world_to_ecef(lat_deg: float, lon_deg: float) -> np.ndarray:
    """4x4 homogeneous transform of a metric world frame with ENU axes and its origin at (lat, lon, h = 0)."""
    matrix = np.eye(4)
    matrix[:3, :3] = enu_axes(lat_deg, lon_deg).T
    matrix[:3, 3] = geodetic_to_ecef(lat_deg, lon_deg)
    return matrix


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 homogeneous transform to points (..., 3)."""
    return np.asarray(points, dtype=np.float64) @ matrix[:3, :3].T + matrix[:3, 3]

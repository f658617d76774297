"""Plane-geometry helpers for building and driving the sample city (polylines, offsets, arcs)."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline


def arc(center: np.ndarray, radius: float, start_angle: float, end_angle: float, step: float) -> np.ndarray:
    """Points on a circular arc from ``start_angle`` to ``end_angle`` (radians, either direction)."""
    n = max(2, int(np.ceil(abs(end_angle - start_angle) * radius / step)) + 1)
    t = np.linspace(start_angle, end_angle, n)
    return np.asarray(center) + radius * np.stack([np.cos(t), np.sin(t)], axis=1)


def line(start: np.ndarray, end: np.ndarray, step: float) -> np.ndarray:
    n = max(2, int(np.ceil(np.linalg.norm(np.subtract(end, start)) / step)) + 1)
    return np.linspace(start, end, n)


def cubic_bezier(p0, p1, p2, p3, step: float) -> np.ndarray:
    """A smooth turn between two lane ends: control points along the start and end headings."""
    p0, p1, p2, p3 = (np.asarray(p, dtype=np.float64) for p in (p0, p1, p2, p3))
    approx = np.linalg.norm(p1 - p0) + np.linalg.norm(p2 - p1) + np.linalg.norm(p3 - p2)
    t = np.linspace(0.0, 1.0, max(2, int(np.ceil(approx / step)) + 1))[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length along a polyline, starting at 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def tangents(points: np.ndarray) -> np.ndarray:
    """Unit tangent at every vertex (central differences; second-order one-sided at the ends, so that
    offset curves of consecutive pieces of an arc meet without a kink)."""
    d = np.gradient(points, axis=0, edge_order=2 if len(points) > 2 else 1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def left_normals(points: np.ndarray) -> np.ndarray:
    t = tangents(points)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def offset(points: np.ndarray, distance: float) -> np.ndarray:
    """The polyline shifted ``distance`` metres to its left (negative: right)."""
    return points + distance * left_normals(points)


def resample(points: np.ndarray, step: float) -> np.ndarray:
    """Resample a polyline at (almost) uniform arc-length spacing, keeping both ends."""
    s = arc_length(points)
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


class Path:
    """A smooth curve through a polyline's vertices, parametrised by arc length, for driving along it.

    Driving the raw polyline would turn the velocity abruptly at every vertex, which finite differences
    read as acceleration spikes; a cubic spline through the vertices, sampled every ``spacing`` metres,
    keeps the motion smooth while staying within millimetres of the map's polyline.
    """

    def __init__(self, points: np.ndarray, spacing: float = 0.2):
        points = np.asarray(points, dtype=np.float64)
        chord = arc_length(points)
        spline = CubicSpline(chord, points, axis=0)
        t = np.linspace(0.0, chord[-1], max(2, int(np.ceil(chord[-1] / spacing)) + 1))
        self.points = spline(t)
        self.s = arc_length(self.points)
        self.length = float(self.s[-1])
        t = tangents(self.points)
        self._heading = np.unwrap(np.arctan2(t[:, 1], t[:, 0]))
        self.curvature = np.gradient(self._heading, self.s)  # signed, 1/m, at every sample point

    def position(self, s: np.ndarray) -> np.ndarray:
        s = np.clip(s, 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])], -1)

    def heading(self, s: np.ndarray) -> np.ndarray:
        """Heading interpolated between vertex tangents, so yaw changes smoothly along curves."""
        return np.interp(s, self.s, self._heading)

    def pose(self, s: np.ndarray, lateral: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Position shifted ``lateral`` metres to the left, and the heading, at arc lengths ``s``."""
        h = self.heading(s)
        p = self.position(s)
        lateral = np.asarray(lateral, dtype=np.float64)
        return p + lateral[..., None] * np.stack([-np.sin(h), np.cos(h)], -1), h

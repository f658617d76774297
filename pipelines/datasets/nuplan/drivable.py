"""The nuPlan drivable area (the devkit's union of road segments, intersections, generic drivable areas and
car parks), read from the release's GeoPackage, and how far footprint corners lie outside it: the
``DrivableMap`` the closed loop's scoring (``pipelines.closed_loop.scoring``) takes for a nuPlan map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely

from pipelines.datasets.nuplan.map_reader import drivable_area, resolve_map


class DrivableArea:
    """One map's drivable area; ``outside_m`` is 0 for points inside, else the distance to the area."""

    def __init__(self, geometry: shapely.Geometry) -> None:
        self.geometry = geometry
        shapely.prepare(self.geometry)

    @classmethod
    def from_release(cls, maps_root: Path, map_name: str) -> DrivableArea:
        return cls(drivable_area(resolve_map(maps_root, map_name)))

    def outside_m(self, points: np.ndarray) -> np.ndarray:
        """points (..., 2) world -> (...) metres outside the drivable area."""
        flat = points.reshape(-1, 2)
        out = np.zeros(len(flat))
        inside = shapely.contains_xy(self.geometry, flat[:, 0], flat[:, 1])
        if not inside.all():
            out[~inside] = shapely.distance(shapely.points(flat[~inside]), self.geometry)
        return out.reshape(points.shape[:-1])

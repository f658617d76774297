"""A shards map as the lane-following models read it (the IDM planner, pipelines/closed_loop/idm_planner.py, and the
lane-graph IDM agents, pipelines/closed_loop/idm_agents.py): the ``ShapelyMap`` of ``lane_route.planner_map``, each
lane row's id, which lanes a traffic light controls, and the geometry key that finds the map lanes of a scene's
nearby lanes (whose lights ``SceneArrays.light_onehot`` holds)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import InputError
from core.scene import MapArrays
from modules.metrics.nuplan.trace import ShapelyMap
from pipelines.closed_loop.lane_route import planner_map
from pipelines.closed_loop.scenes import EvalScene

# SceneArrays.light_onehot's columns: green, yellow, red, unknown (pipelines/features.py index_scene)
GREEN, RED = 0, 2


@dataclass
class LaneMap:
    """``map_api``, the id of each lane row (``ids``), the lanes with a traffic light (``has_light``) and the rows
    of each lane geometry (``rows``, keyed by its bytes)."""

    map_api: ShapelyMap
    ids: list[str]
    rows: dict[bytes, list[int]]
    has_light: frozenset[str] = frozenset()

    @classmethod
    def build(cls, arrays: MapArrays, map_id: str) -> LaneMap:
        ids = [""] * len(arrays.lane_index)
        for lane_id, row in arrays.lane_index.items():
            ids[row] = lane_id
        rows: dict[bytes, list[int]] = {}
        for row, geometry in enumerate(arrays.lane_geometry):
            rows.setdefault(geometry.tobytes(), []).append(row)
        lights = frozenset(ids[r] for r in np.flatnonzero(np.asarray(arrays.lane_has_light, bool)))
        return cls(planner_map(arrays, map_id), ids, rows, lights)

    def scene_lane_ids(self, scene: EvalScene) -> np.ndarray:
        """The map id of each of the scene's nearby lanes (``SceneArrays.lanes``, ``light_onehot``'s columns):
        ``index_scene`` keeps map rows in map order, so each is the first row after the previous one with its
        geometry."""
        out, previous = [], -1
        for lane in scene.arrays.lanes:
            row = next((r for r in self.rows.get(lane.tobytes(), ()) if r > previous), None)
            if row is None:
                raise InputError(f"scene {scene.scene_id}: its lanes are not those of map {scene.map_id} (shards "
                                 "converted with other lane_points?)")
            out.append(self.ids[row])
            previous = row
        return np.array(out, object)

"""The centreline path the IDM planner (pipelines/closed_loop/idm_planner.py) follows from the ego's initial pose: the
nuPlan devkit's route handling, on the shards' map as a ``ShapelyMap``.

- route (``_initialize_route_plan``, nuplan/planning/simulation/planner/abstract_idm_planner.py): each of the
  scenario's roadblock ids is looked up as a roadblock, else as a roadblock connector (``get_map_object`` on
  ROADBLOCK, then ROADBLOCK_CONNECTOR); ids the map lacks are dropped. The candidate edges are every lane and
  connector of the route's roadblocks.
- starting edge (``IDMPlanner._get_starting_edge``, planner/idm_planner.py): among the edges of the route's first two
  roadblocks, the first whose polygon contains the ego's centre, else the one nearest the ego's footprint.
- search (``IDMPlanner._breadth_first_search`` and ``BreadthFirstSearch.search``, planner/utils/
  breadth_first_search.py): breadth first along successors, restricted to the candidates, to an edge of the route's
  last roadblock at the depth of the route's length (one less when the start lies in the second roadblock); where
  none is reached, the devkit's "longest route found": the path to the last edge enqueued.
- path (``IDMPlanner._initialize_ego_path``): the edges' centrelines concatenated, a point coinciding with the one
  before it once, with arc length and heading per point, and per point its edge's speed limit, ``fallback_speed``
  where it has none (the devkit's ``speed_limit_mps or target_velocity``). Unlike the devkit's
  ``create_path_from_se2`` (observation/idm/utils.py), which drops the last point, the path keeps it.

Fallbacks (``LanePath.fallbacks`` names those taken, ``FALLBACKS`` says what each means; the planner warns once per
kind): a scene without a route (Lyft, or none of its first two roadblocks with a lane in the map), where the devkit
asserts, gets as candidates the lanes its logged ego centre passes through (the expert's lanes, which nuPlan's routes
are the roadblocks of), the starting edge among them (else among all lanes), and the search runs with no target
until no candidate successor is left; an unreachable route end and a starting lane without a speed limit take the
devkit's own fallbacks. A route of one roadblock, which the devkit also asserts against, searches the starting edge
in it alone (target depth 1, silently: the rule for two, shortened).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import shapely

from core.errors import InputError
from core.scene import MapArrays
from modules.metrics.nuplan.trace import ShapelyMap, box_polygons
from pipelines.closed_loop.nuplan_score import shapely_map

# shapely_map's roadblock ids (pipelines/closed_loop/nuplan_score.py), in the devkit's look-up order
ROADBLOCK_LAYERS = ("roadblock", "roadblock_connector")

FALLBACKS = {
    "no_route": "it has no route (or none of its roadblocks is in the map): the candidate edges are the lanes its "
                "logged ego centre passes through, searched to the longest route",
    "route_not_found": "no path along its route reaches the route's last roadblock: the longest route found is "
                       "followed (the devkit's fallback)",
    "no_speed_limit": "its starting lane has no speed limit: the target speed is the planner's target velocity (the "
                      "devkit's fallback)",
}


@dataclass(frozen=True)
class LanePath:
    """The route plan's edges in driving order and their concatenated centreline: points [n, 2] (world), arc length
    [n] from 0, heading [n] (unwrapped), speed limit [n] m/s; the candidate edges (the route's lanes and connectors,
    which red lights are looked up in) and the fallbacks taken."""

    edges: tuple[str, ...]
    xy: np.ndarray
    arc: np.ndarray
    heading: np.ndarray
    speed_limit: np.ndarray
    candidates: frozenset[str]
    fallbacks: tuple[str, ...] = ()


def planner_map(arrays: MapArrays, map_id: str = "") -> ShapelyMap:
    """The planner's map of one shards map: ``shapely_map``'s lanes and connectors, a lane without a polygon (Lyft
    stores none) given the ring of its left and right boundaries. The drivable area, which the planner never asks
    for, is left empty rather than the union of every lane."""
    n = len(arrays.lane_geometry)
    polygons = arrays.lane_polygons if len(arrays.lane_polygons) == n else np.full(n, None, object)
    missing = np.array([p is None for p in polygons], bool)
    if missing.any():
        polygons = polygons.copy()
        rings = np.concatenate([arrays.lane_geometry[missing, :, 2:4], arrays.lane_geometry[missing, ::-1, 4:6]], 1)
        polygons[missing] = shapely.make_valid(shapely.polygons(rings))
    return shapely_map(replace(arrays, lane_polygons=polygons), shapely.Polygon(), map_id)


def route_roadblocks(map_api: ShapelyMap, roadblock_ids: Sequence[str]) -> list[str]:
    """The map's roadblocks of a scenario's route ids, each a roadblock, else a roadblock connector; unknown ids
    dropped (``_initialize_route_plan``)."""
    out = []
    for roadblock in roadblock_ids:
        found = [f"{layer}:{roadblock}" for layer in ROADBLOCK_LAYERS if f"{layer}:{roadblock}" in map_api.roadblocks]
        out += found[:1]
    return out


def starting_edge(map_api: ShapelyMap, edges: Sequence[str], ego_box: np.ndarray) -> str:
    """``_get_starting_edge``: the first edge whose polygon contains the ego's centre (``ego_box`` x, y, yaw,
    length, width of the footprint), else the first of those nearest its footprint."""
    footprint = box_polygons(np.asarray(ego_box, np.float64))
    best, closest = None, np.inf
    for edge in edges:
        if map_api.contains(edge, ego_box[:2]):
            return edge
        distance = map_api.lanes[edge].polygon.distance(footprint)
        if distance < closest:
            best, closest = edge, distance
    return best


def breadth_first_search(map_api: ShapelyMap, start: str, candidates: frozenset[str], target_roadblock: str | None,
                         target_depth: int) -> tuple[list[str], bool]:
    """``BreadthFirstSearch.search``, level by level: the path from ``start`` (depth 1) to the first edge of
    ``target_roadblock`` at ``target_depth``, successors restricted to ``candidates``; when none, the path to the
    last edge enqueued (an edge may be enqueued twice; a later parent replaces an earlier one at the same depth).
    ``target_roadblock`` None searches to ``target_depth`` or until no successor is left."""
    parent: dict[tuple[str, int], str | None] = {(start, 1): None}
    level, end = [start], (start, 1)
    for depth in range(1, target_depth + 1):
        following = []
        for edge in level:
            if target_roadblock is not None and map_api.roadblock_of(edge) == target_roadblock \
                    and depth == target_depth:
                return _backtrack(parent, (edge, depth)), True
            for successor in map_api.outgoing(edge):
                if successor in candidates:
                    following.append(successor)
                    parent[(successor, depth + 1)] = edge
                    end = (successor, depth + 1)
        if not following:
            break
        level = following
    return _backtrack(parent, end), False


def _backtrack(parent: dict[tuple[str, int], str | None], end: tuple[str, int]) -> list[str]:
    path = [end[0]]
    edge, depth = end
    while parent[(edge, depth)] is not None:
        edge, depth = parent[(edge, depth)], depth - 1
        path.append(edge)
    return path[::-1]


def lane_path(map_api: ShapelyMap, roadblock_ids: Sequence[str], ego_box: np.ndarray, log_centres: np.ndarray,
              fallback_speed: float) -> LanePath:
    """The path of a scene whose route is ``roadblock_ids`` from the ego's footprint ``ego_box`` (centre x, y, yaw,
    length, width) at the simulation's start; ``log_centres`` [F, 2], the logged ego centres, give the route of a
    scene without one (``FALLBACKS["no_route"]``)."""
    fallbacks = []
    blocks = route_roadblocks(map_api, roadblock_ids)
    candidates = frozenset(e for block in blocks for e in map_api.interior_edges(block))
    first = [e for block in blocks[:2] for e in map_api.interior_edges(block)]
    if first:
        start = starting_edge(map_api, first, ego_box)
        offset = 1 if len(blocks) > 1 and map_api.roadblock_of(start) == blocks[1] else 0
        edges, found = breadth_first_search(map_api, start, candidates, blocks[-1], len(blocks) - offset)
        fallbacks += [] if found else ["route_not_found"]
    else:
        fallbacks.append("no_route")
        passed = map_api.containing_any(log_centres)
        candidates = frozenset(passed)
        start = starting_edge(map_api, passed or list(map_api.lanes), ego_box)
        if start is None:
            raise InputError("the IDM planner's map has no lanes to follow")
        edges, _ = breadth_first_search(map_api, start, candidates, None, len(candidates))
    limits = [map_api.speed_limit(e) for e in edges]
    if not limits[0]:
        fallbacks.append("no_speed_limit")
    xy, arc, heading, piece = join_centrelines([np.asarray(map_api.baseline(e).coords)[:, :2] for e in edges])
    if len(xy) < 2:
        raise InputError(f"the IDM planner's route {', '.join(edges)} has no length (its centrelines are one point)")
    speed = np.array([limit or fallback_speed for limit in limits])[piece]
    return LanePath(tuple(edges), xy, arc, heading, speed, candidates, tuple(fallbacks))


def join_centrelines(pieces: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Polylines [n_i, 2] laid end to end as one path (``_initialize_ego_path``; the IDM agents' paths too), a point
    coinciding with the one before it dropped: points [n, 2], arc length [n] from 0, heading [n] (unwrapped, from
    central differences) and the index of each point's polyline [n]."""
    xy = np.concatenate(pieces)
    piece = np.repeat(np.arange(len(pieces)), [len(p) for p in pieces])
    keep = np.concatenate([[True], ~np.isclose(np.linalg.norm(np.diff(xy, axis=0), axis=1), 0.0)])
    xy, piece = xy[keep], piece[keep]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    tangent = np.gradient(xy, axis=0) if len(xy) > 1 else np.array([[1.0, 0.0]])
    return xy, arc, np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0])), piece

"""Which lanes / lane connectors the ego occupies, frame by frame: the devkit's route extraction that several metrics
share (nuplan/planning/metrics/utils/route_extractor.py, used by ``EgoLaneChangeStatistics.compute`` in
evaluation_metrics/common/ego_lane_change.py).

- ``center_route``: the route objects of a sequence of centre points (``get_route``);
- ``corners_route``: the route objects of each footprint corner (``extract_corners_route``);
- ``in_common_or_connected``: per frame, whether all four corners share a route object or lie in connected ones
  (``extract_common_or_connecting_route_objs``), the "ego in one lane" test of the collision and TTC rules.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from modules.metrics.nuplan.trace import EgoTrace, NuplanMap

Route = list[list[str]]

PROXIMAL_CONNECTOR_M = 5.0  # get_route: keep the previous lane connector while within 5 m of it


def _with_candidates(map_api: NuplanMap, xy: np.ndarray, candidates: Sequence[str]) -> list[str]:
    """``get_route_obj_with_candidates``: the candidates containing xy; if none and there is a single candidate,
    its successors containing xy."""
    found = [c for c in candidates if map_api.contains(c, xy)]
    if not found and len(candidates) == 1:
        found = [o for o in map_api.outgoing(candidates[0]) if map_api.contains(o, xy)]
    return found


def center_route(map_api: NuplanMap, points: np.ndarray) -> Route:
    """Route objects of centre points [T, 2] (``get_route``, route_extractor.py): keep the previous frame's objects
    (or the single previous object's successors) that contain the point, else search the map (the lane containing
    it, else every connector containing it); when the previous frame was in a connector and the point now lies in
    another connector, or in no object but inside an intersection, keep those previous connectors that are within
    5 m of the point; finally cut frames with several connectors down (``remove_extra_lane_connectors``)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
        raise ValueError(f"route points must have shape [T, 2] with T > 0, got {points.shape}")
    route: Route = []
    current: list[str] = []
    for ind, xy in enumerate(points):
        if current:
            current = _with_candidates(map_api, xy, current)
        if not current:
            current = map_api.route_objects_at(xy)
            previous = route[-1] if route else []
            if (ind > 1 and previous and map_api.is_connector(previous[0])
                    and ((current and map_api.is_connector(current[0]))
                         or (not current and bool(map_api.in_intersection(xy[None])[0])))):
                proximal = [o for o in previous if map_api.distance_to(o, xy) < PROXIMAL_CONNECTOR_M]
                if proximal:
                    current = proximal
        route.append(list(current))

    rev = route[::-1]
    for ind in range(1, len(rev)):
        objs = rev[ind]
        if len(objs) <= 1:
            continue
        nxt = rev[ind - 1]
        if len(objs) > len(nxt) and all(o in objs for o in nxt):
            rev[ind] = list(nxt)
        if nxt and not map_api.is_connector(nxt[0]):
            feeding = set(map_api.incoming(nxt[0]))
            keep = [o for o in objs if o in feeding]
            if keep:
                rev[ind] = keep
    return rev[::-1]


def simplify_route(route: Route) -> Route:
    """``get_route_simplified``: from the first non-empty frame on, keep a frame's objects only when non-empty and
    sharing no id with the last kept entry."""
    out: Route = []
    for objs in route:
        if not objs:
            continue
        if not out or not set(out[-1]) & set(objs):
            out.append(objs)
    return out


def corners_route(map_api: NuplanMap, corners: np.ndarray) -> list[list[list[str]]]:
    """Route objects of each footprint corner, corners [T, 4, 2] in FL, RL, RR, FR order (``extract_corners_route``):
    each corner first tries the previous frame's objects of all corners (``_with_candidates``), else searches the
    map. As in the devkit, objects found by a map search at frame index 1 also join that frame's candidate set."""
    corners = np.asarray(corners, dtype=np.float64)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners must have shape [T, 4, 2], got {corners.shape}")
    out: list[list[list[str]]] = []
    candidates: list[str] = []
    for ind, frame in enumerate(corners):
        frame_objs: list[list[str]] = []
        next_candidates: list[str] = []
        for xy in frame:
            objs = _with_candidates(map_api, xy, candidates) if candidates else []
            if not objs:
                objs = map_api.route_objects_at(xy)
                if ind == 1:
                    candidates += [o for o in objs if o not in candidates]
            next_candidates += [o for o in objs if o not in next_candidates]
            frame_objs.append(objs)
        out.append(frame_objs)
        candidates = next_candidates
    return out


def common_or_connected(map_api: NuplanMap, corner_objs: list[list[str]]) -> set[str] | None:
    """``extract_common_or_connecting_route_objs`` for one frame's corner objects (FL, RL, RR, FR): the empty set
    when every corner is outside all lanes, None when only some are; else the objects all corners share; else the
    connected ones (a rear corner in the other rear corner's object or its successor, and each front corner in the
    opposite rear corner's object or successor, through its own object or predecessor); else None."""
    empty = [not objs for objs in corner_objs]
    if all(empty):
        return set()
    if any(empty):
        return None
    ids = [set(objs) for objs in corner_objs]
    common = set.intersection(*ids)
    if common:
        return common
    fl, rl, rr, fr = ids

    def out_edges(objs: set[str]) -> set[str]:
        return {o for obj in objs for o in map_api.outgoing(obj)}

    def in_edges(objs: set[str]) -> set[str]:
        return {o for obj in objs for o in map_api.incoming(obj)}

    rr_or_next = rr | out_edges(rr)
    rl_or_next = rl | out_edges(rl)
    rear = (rl & rr_or_next) | (rr & rl_or_next)
    if not rear:
        return None
    fl_rr = (fl | in_edges(fl)) & rr_or_next
    fr_rl = (fr | in_edges(fr)) & rl_or_next
    connected = fl_rr & fr_rl
    return connected or None


def in_common_or_connected(map_api: NuplanMap, ego: EgoTrace) -> np.ndarray:
    """[T] True where the ego's corners are in common or connected route objects
    (``get_timestamps_in_common_or_connected_route_objs``: a frame counts when the set is non-empty), i.e. not
    across lanes and not off the lanes."""
    return np.array([bool(common_or_connected(map_api, objs)) for objs in corners_route(map_api, ego.corners)])

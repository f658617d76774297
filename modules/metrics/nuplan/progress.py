"""``ego_progress_along_expert_route`` and ``ego_is_making_progress``: the ego's progress along the expert's route,
as a ratio of the expert's.

Sources: ``EgoProgressAlongExpertRouteStatistics.compute`` and ``PerFrameProgressAlongRouteComputer`` in
nuplan/planning/metrics/evaluation_metrics/common/ego_progress_along_expert_route.py; ``get_route``,
``get_route_simplified`` and ``get_route_baseline_roadblock_linkedlist`` in nuplan/planning/metrics/utils/
route_extractor.py; ``EgoIsMakingProgressStatistics.compute`` in
nuplan/planning/metrics/evaluation_metrics/common/ego_is_making_progress.py. Thresholds from
nuplan/planning/script/config/common/simulation_metric/low_level/ego_progress_along_expert_route_statistics.yaml
and .../high_level/ego_is_making_progress_statistics.yaml.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import LineString, Point

from modules.metrics.nuplan.routes import center_route, simplify_route
from modules.metrics.nuplan.trace import EgoTrace, NuplanMap

PROGRESS_FLOOR_M = 2.0  # score_progress_threshold: 2 m floor on both progresses, and the backward limit
MIN_PROGRESS_RATIO = 0.2  # min_progress_threshold of ego_is_making_progress


@dataclass(frozen=True)
class RouteBlock:
    """One entry of the devkit's ``RouteRoadBlockLinkedList``: a roadblock and the baseline of the first route
    object the expert was in there."""

    roadblock_id: str
    baseline: LineString


@dataclass(frozen=True)
class ProgressResult:
    expert_progress_m: float
    ego_progress_m: float
    ego_steps: np.ndarray  # [T] per-frame ego progress (the devkit's time series); empty without a route
    ratio: float  # ego_expert_progress_along_route_ratio, the metric's score
    has_route: bool


def _along(line: LineString, xy) -> float:
    return float(line.project(Point(float(xy[0]), float(xy[1]))))


def expert_route_blocks(map_api: NuplanMap, expert_points: np.ndarray) -> list[RouteBlock]:
    """The expert's route as roadblock / baseline pairs (``get_route_baseline_roadblock_linkedlist`` over
    ``get_route_simplified(get_route(...))``): each simplified entry's first object gives a roadblock; a new pair
    starts whenever that roadblock differs from the previous pair's."""
    blocks: list[RouteBlock] = []
    for objs in simplify_route(center_route(map_api, expert_points)):
        rb = map_api.roadblock_of(objs[0])
        if not blocks or blocks[-1].roadblock_id != rb:
            blocks.append(RouteBlock(rb, map_api.baseline(objs[0])))
    return blocks


def progress_along_route(blocks: list[RouteBlock], points: np.ndarray, map_api: NuplanMap) -> np.ndarray:
    """[T] per-frame progress of points [T, 2] along the route (``PerFrameProgressAlongRouteComputer.__call__``).

    Frame 0 gives 0 and measures the distance along the first block's baseline. While the point stays in the
    current roadblock, a frame's progress is the change of that distance. When it leaves, the later blocks are
    searched in order for one containing it (the last block is tested but never skipped over); if found, progress is
    (rest of the old baseline after the previous distance) + (distance along the new baseline minus that of the old
    baseline's end point) + for each block skipped on the way (distance along it of the next block's baseline start
    minus that of the previous baseline's end), and the new block becomes current; if none is found, 0.
    """
    steps = [0.0]
    cur = 0
    prev = _along(blocks[cur].baseline, points[0])
    for xy in points[1:]:
        if map_api.roadblock_contains(blocks[cur].roadblock_id, xy):
            dist = _along(blocks[cur].baseline, xy)
            steps.append(dist - prev)
            prev = dist
            continue
        gained, skipped_gain, skipped = 0.0, 0.0, None
        nxt = cur + 1
        while nxt < len(blocks):
            if map_api.roadblock_contains(blocks[nxt].roadblock_id, xy):
                old = blocks[cur].baseline
                old_end = old.coords[-1]
                new = blocks[nxt].baseline
                dist = _along(new, xy)
                gained = (old.length - prev) + (dist - _along(new, old_end)) + skipped_gain
                cur, prev = nxt, dist
                break
            if nxt + 1 >= len(blocks):
                break
            # compute_progress_for_skipped_road_block
            last_point = blocks[skipped if skipped is not None else cur].baseline.coords[-1]
            skipped = nxt
            start_dist = _along(blocks[skipped].baseline, last_point)
            nxt += 1
            next_start = blocks[nxt].baseline.coords[0]
            skipped_gain += _along(blocks[skipped].baseline, next_start) - start_dist
        steps.append(gained)
    return np.asarray(steps)


def progress_ratio(ego_progress_m: float, expert_progress_m: float, floor_m: float = PROGRESS_FLOOR_M) -> float:
    """The ratio rule of ``EgoProgressAlongExpertRouteStatistics.compute``: 0 when the ego's total progress is
    below -2 m (driving backwards); else min(1, max(ego, 2 m) / max(expert, 2 m)), so an expert moving under 2 m
    counts as 2 m (a stationary expert and ego give 1)."""
    if ego_progress_m < -floor_m:
        return 0.0
    return float(min(1.0, max(ego_progress_m, floor_m) / max(expert_progress_m, floor_m)))


def ego_progress_along_expert_route(ego: EgoTrace, expert: EgoTrace, map_api: NuplanMap,
                                    floor_m: float = PROGRESS_FLOOR_M) -> ProgressResult:
    """Ego and expert progress along the expert's route (centres, ``extract_ego_center``) and their ratio
    (``progress_ratio``). Without a route (the expert's centre in no lane or connector at any frame, e.g. a car
    park) the ratio is 1 and the expert's progress 0, as the devkit scores it."""
    blocks = expert_route_blocks(map_api, expert.center[:, :2])
    if not blocks:
        return ProgressResult(0.0, 0.0, np.zeros(0), 1.0, False)
    ego_steps = progress_along_route(blocks, ego.center[:, :2], map_api)
    expert_steps = progress_along_route(blocks, expert.center[:, :2], map_api)
    ego_total, expert_total = float(np.sum(ego_steps)), float(np.sum(expert_steps))
    return ProgressResult(expert_total, ego_total, ego_steps, progress_ratio(ego_total, expert_total, floor_m), True)


def ego_is_making_progress(ratio: float, min_ratio: float = MIN_PROGRESS_RATIO) -> float:
    """``EgoIsMakingProgressStatistics``: 1 when the progress ratio is at least 0.2, else 0."""
    return 1.0 if ratio >= min_ratio else 0.0

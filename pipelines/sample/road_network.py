"""The sample city's road network: a signalised 4-way intersection whose arms close into two curved loops.

Layout (city frame, metres, right-hand traffic): an arterial (2 lanes each way) crosses the intersection at
the origin east-west, a second one north-south. The east and north arms are joined by a 270-degree curve of
radius ``ARM_LENGTH`` (the NE "petal"), the west and south arms by its 180-degree rotation, so every lane
leads back to the intersection and traffic can circulate for as long as we simulate. Each road is stored as
a reference line cut into short segments (lane groups); lanes are offset curves of it, so neighbouring lanes
are parallel and lane changes keep the same reference coordinate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from pipelines.sample import geometry as g
from pipelines.sample.city import Crosswalk, Lane, RoadMap, TrafficLight

LANE_WIDTH = 3.5
LANES_PER_DIRECTION = 2
ROAD_HALF_WIDTH = LANE_WIDTH * LANES_PER_DIRECTION  # kerb line, from the road centre line
STOP_LINE = 14.0  # distance of the stop lines (where arms start) from the intersection centre
ARM_LENGTH = 120.0  # arms end here; the curved loops have this radius
CROSSWALK_BAND = (10.0, 13.0)  # distance from the centre of the crosswalk's near and far edges
VERGE = (ROAD_HALF_WIDTH, 9.5)  # lateral band between kerb and sidewalk: parking, street furniture
SIDEWALK = (9.5, 12.5)
SPEED_LIMIT = 13.4  # 30 mph
ARM_SEGMENTS = 3
LOOP_SEGMENTS = 16
POINT_STEP = 2.0
CONNECTOR_STEP = 1.0

SIDES = ("E", "N", "W", "S")  # counter-clockwise; turning left from side i exits at side i - 1
SIDE_DIRECTION = {"E": np.array([1.0, 0.0]), "N": np.array([0.0, 1.0]),
                  "W": np.array([-1.0, 0.0]), "S": np.array([0.0, -1.0])}


@dataclass(frozen=True)
class RoadDirection:
    """One direction of one road: its lane groups in driving order and the intersection sides it links."""

    name: str
    group_ids: tuple[str, ...]
    references: tuple[np.ndarray, ...]  # reference line of each group, in driving order
    exit_side: str  # the intersection side it leaves from (its start)
    approach_side: str  # the intersection side it arrives at (its end)
    loop_groups: frozenset[str]  # groups on the curved loop


def _rotate180(points: np.ndarray) -> np.ndarray:
    return -points


def _road_pieces() -> list[tuple[np.ndarray, bool]]:
    """Reference pieces of the NE road from the east stop line to the north one; flag = on the curve.

    Every piece is generated from its exact line or arc, so vertices are evenly spaced and offset curves
    (lanes, boundaries) have no kinks at piece joints.
    """
    pieces = []
    for x0, x1 in _pairs(np.linspace(STOP_LINE, ARM_LENGTH, ARM_SEGMENTS + 1)):
        pieces.append((g.line((x0, 0.0), (x1, 0.0), POINT_STEP), False))
    for a0, a1 in _pairs(np.linspace(-np.pi / 2, np.pi, LOOP_SEGMENTS + 1)):
        pieces.append((g.arc((ARM_LENGTH, ARM_LENGTH), ARM_LENGTH, a0, a1, POINT_STEP), True))
    for y0, y1 in _pairs(np.linspace(ARM_LENGTH, STOP_LINE, ARM_SEGMENTS + 1)):
        pieces.append((g.line((0.0, y0), (0.0, y1), POINT_STEP), False))
    return pieces


def _pairs(edges: np.ndarray):
    return zip(edges[:-1], edges[1:], strict=True)


def road_directions() -> tuple[RoadDirection, ...]:
    """The four one-way carriageways: NE road forward / backward and its rotated twin."""
    pieces = _road_pieces()
    out = []
    for road, transform, exits in (("R1", lambda p: p, ("E", "N")), ("R2", _rotate180, ("W", "S"))):
        fwd = [transform(p) for p, _ in pieces]
        on_loop = [flag for _, flag in pieces]
        bwd = [p[::-1] for p in fwd[::-1]]
        for name, refs, loops, exit_side, approach_side in (
            (f"{road}f", fwd, on_loop, exits[0], exits[1]),
            (f"{road}b", bwd, on_loop[::-1], exits[1], exits[0]),
        ):
            ids = tuple(f"{name}_{k:02d}" for k in range(len(refs)))
            loop_ids = frozenset(i for i, flag in zip(ids, loops, strict=True) if flag)
            out.append(RoadDirection(name, ids, tuple(refs), exit_side, approach_side, loop_ids))
    return tuple(out)


def lane_offset(lane_index: int) -> float:
    """Lateral offset (left positive) of a lane's centre from its direction's reference line."""
    return -(LANE_WIDTH / 2 + LANE_WIDTH * lane_index)


def _road_lanes(direction: RoadDirection, boundaries: dict[str, np.ndarray]) -> list[dict]:
    lanes = []
    n = len(direction.group_ids)
    for k, (gid, ref) in enumerate(zip(direction.group_ids, direction.references, strict=True)):
        for j in range(LANES_PER_DIRECTION + 1):
            boundaries[f"{gid}_b{j}"] = g.offset(ref, -LANE_WIDTH * j)
        is_approach = k == n - 1
        for i in range(LANES_PER_DIRECTION):
            lane_change = not is_approach
            lanes.append(dict(
                lane_id=f"{gid}_{i}",
                centerline=g.offset(ref, lane_offset(i)),
                left_boundary=boundaries[f"{gid}_b{i}"],
                right_boundary=boundaries[f"{gid}_b{i + 1}"],
                left_boundary_id=f"{gid}_b{i}",
                right_boundary_id=f"{gid}_b{i + 1}",
                successors=(f"{direction.group_ids[k + 1]}_{i}",) if not is_approach else (),
                predecessors=(f"{direction.group_ids[k - 1]}_{i}",) if k > 0 else (),
                left_neighbour=f"{gid}_{i - 1}" if lane_change and i > 0 else None,
                right_neighbour=f"{gid}_{i + 1}" if lane_change and i < LANES_PER_DIRECTION - 1 else None,
                speed_limit_mps=SPEED_LIMIT,
                group_id=gid,
                lane_index=i,
                signal_id=f"TL_{direction.approach_side}" if is_approach else None,
                can_have_parked_cars=(direction.name.endswith("f") and gid in direction.loop_groups
                                      and i == LANES_PER_DIRECTION - 1),
            ))
    return lanes


def movements(approach_side: str) -> dict[str, str]:
    """Exit side of each turn from an approach side."""
    i = SIDES.index(approach_side)
    return {"left": SIDES[(i - 1) % 4], "straight": SIDES[(i + 2) % 4], "right": SIDES[(i + 1) % 4]}


# (lane index at the approach, turn, lane index at the exit): lefts from the inner lane, rights from the outer.
CONNECTOR_PATTERN = (("left", 0), ("straight", 0), ("straight", 1), ("right", 1))
TURN_SPEED = {"left": 6.0, "straight": SPEED_LIMIT, "right": 4.5}


def signal_of(side: str, turn: str) -> str:
    """The light governing a movement: protected lefts have their own (``TL_NL``), through and right share one."""
    return f"TL_{side}L" if turn == "left" else f"TL_{side}"


def _connector_geometry(start: np.ndarray, start_dir: np.ndarray, end: np.ndarray, end_dir: np.ndarray,
                        turn: str) -> np.ndarray:
    if turn == "straight":
        return g.line(start, end, CONNECTOR_STEP)
    radius = np.linalg.norm(end - start) / np.sqrt(2.0)
    k = 0.5523 * radius  # cubic Bezier control length that best approximates a quarter circle
    return g.cubic_bezier(start, start + k * start_dir, end - k * end_dir, end, CONNECTOR_STEP)


def build_road_map() -> RoadMap:
    """Build the static city: lanes, connectors, signals, crosswalks and the nuPlan area layers."""
    dirs = road_directions()
    boundaries: dict[str, np.ndarray] = {}
    lane_dicts = [lane for d in dirs for lane in _road_lanes(d, boundaries)]
    by_id = {lane["lane_id"]: lane for lane in lane_dicts}
    approach_of = {d.approach_side: d for d in dirs}
    exit_of = {d.exit_side: d for d in dirs}
    lights = {}
    for side in SIDES:
        appr = approach_of[side]
        connector_ids = {"through": [], "left": []}
        for (turn, i) in CONNECTOR_PATTERN:
            exit_dir = exit_of[movements(side)[turn]]
            src = by_id[f"{appr.group_ids[-1]}_{i}"]
            dst = by_id[f"{exit_dir.group_ids[0]}_{i}"]
            p0, p3 = src["centerline"][-1], dst["centerline"][0]
            d0 = g.tangents(src["centerline"])[-1]
            d3 = g.tangents(dst["centerline"])[0]
            center = _connector_geometry(p0, d0, p3, d3, turn)
            cid = f"C_{side}_{turn}_{i}"
            boundaries[f"{cid}_bl"] = g.offset(center, LANE_WIDTH / 2)
            boundaries[f"{cid}_br"] = g.offset(center, -LANE_WIDTH / 2)
            lane_dicts.append(dict(
                lane_id=cid, centerline=center,
                left_boundary=boundaries[f"{cid}_bl"], right_boundary=boundaries[f"{cid}_br"],
                left_boundary_id=f"{cid}_bl", right_boundary_id=f"{cid}_br",
                successors=(dst["lane_id"],), predecessors=(src["lane_id"],),
                left_neighbour=None, right_neighbour=None,
                speed_limit_mps=TURN_SPEED[turn], group_id=f"C_{side}{movements(side)[turn]}",
                lane_index=i, is_connector=True, turn=turn, signal_id=signal_of(side, turn),
            ))
            src["successors"] = src["successors"] + (cid,)
            dst["predecessors"] = dst["predecessors"] + (cid,)
            connector_ids["left" if turn == "left" else "through"].append(cid)
        stop_a = boundaries[f"{appr.group_ids[-1]}_b0"][-1]
        stop_b = boundaries[f"{appr.group_ids[-1]}_b{LANES_PER_DIRECTION}"][-1]
        across = (stop_b - stop_a) / ROAD_HALF_WIDTH
        outward = SIDE_DIRECTION[side]
        for movement, lanes_used, head in (("through", range(LANES_PER_DIRECTION), stop_b + across * 1.5),
                                           ("left", range(1), stop_a - across * 0.5)):
            sid = signal_of(side, "left" if movement == "left" else "straight")
            lights[sid] = TrafficLight(
                signal_id=sid,
                position=head + outward * 1.0,
                stop_line=np.stack([stop_a, stop_b]),
                approach_lane_ids=tuple(f"{appr.group_ids[-1]}_{i}" for i in lanes_used),
                connector_ids=tuple(connector_ids[movement]),
            )
    lanes = {d["lane_id"]: Lane(**d) for d in lane_dicts}
    return RoadMap(
        lanes=lanes,
        boundaries=boundaries,
        crosswalks=_crosswalks(),
        traffic_lights=lights,
        intersections={"J_0": _ring(_intersection_polygon())},
        road_segments=_road_segments(dirs),
        carpark_areas=_parking_strips(dirs),
        walkways=_walkways(dirs),
    )


def _rotation(side: str) -> np.ndarray:
    c, s = SIDE_DIRECTION[side]
    return np.array([[c, -s], [s, c]])


def _crosswalks() -> dict[str, Crosswalk]:
    near, far = CROSSWALK_BAND
    half = SIDEWALK[0] - 1.0  # reaches past the kerb arcs onto the corners
    base = np.array([[near, -half], [far, -half], [far, half], [near, half]])
    return {f"CW_{side}": Crosswalk(f"CW_{side}", base @ _rotation(side).T, f"TL_{side}") for side in SIDES}


def corner_centers() -> np.ndarray:
    """Centres of the kerb arcs at the four intersection corners (NE, NW, SW, SE)."""
    return np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) * STOP_LINE


KERB_CORNER_RADIUS = STOP_LINE - ROAD_HALF_WIDTH


def _intersection_polygon() -> shapely.Polygon:
    square = shapely.box(-STOP_LINE, -STOP_LINE, STOP_LINE, STOP_LINE)
    corners = [shapely.Point(c).buffer(KERB_CORNER_RADIUS, quad_segs=16) for c in corner_centers()]
    return square.difference(shapely.union_all(corners))


def _ring(poly: shapely.Polygon) -> np.ndarray:
    return np.asarray(poly.exterior.coords)[:-1]


def _strip(ref: np.ndarray, left: float, right: float) -> np.ndarray:
    """Polygon ring between two lateral offsets of a reference line."""
    return np.vstack([g.offset(ref, left), g.offset(ref, right)[::-1]])


def _forward_groups(dirs: tuple[RoadDirection, ...]):
    for d in dirs:
        if d.name.endswith("f"):
            yield from zip(d.group_ids, d.references, [gid in d.loop_groups for gid in d.group_ids],
                           strict=True)


def _road_segments(dirs) -> dict[str, np.ndarray]:
    return {f"RS_{gid}": _strip(ref, ROAD_HALF_WIDTH, -ROAD_HALF_WIDTH) for gid, ref, _ in _forward_groups(dirs)}


def _parking_strips(dirs) -> dict[str, np.ndarray]:
    """Parking along the outside of the curved loops (the forward direction's right-hand side)."""
    return {f"CP_{gid}": _strip(ref, -VERGE[0], -VERGE[1]) for gid, ref, loop in _forward_groups(dirs) if loop}


def _walkways(dirs) -> dict[str, np.ndarray]:
    out = {}
    for gid, ref, _ in _forward_groups(dirs):
        out[f"WW_{gid}_l"] = _strip(ref, SIDEWALK[1], SIDEWALK[0])
        out[f"WW_{gid}_r"] = _strip(ref, -SIDEWALK[0], -SIDEWALK[1])
    for k, c in enumerate(corner_centers()):
        quadrant = shapely.box(*np.minimum(c, c - np.sign(c) * STOP_LINE / 2),
                               *np.maximum(c, c - np.sign(c) * STOP_LINE / 2))
        disc = shapely.Point(c).buffer(KERB_CORNER_RADIUS, quad_segs=16)
        out[f"WW_corner_{k}"] = _ring(quadrant.intersection(disc))
    return out

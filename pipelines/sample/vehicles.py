"""Vehicles and cyclists: lane following with car-following (IDM), red-light stops and lane changes.

A vehicle lives either on a carriageway (a ``RoadDirection``, position = reference coordinate ``u`` plus a
lane index) or on an intersection connector (arc length ``s``). Leaders are found by *lateral occupancy*:
a vehicle occupies its lane and, while changing lanes, its target lane too, so lane changes never need a
special case in car-following. Look-ahead crosses from a carriageway into the chosen connector and from a
connector into the exit lane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.sample import road_network as rn
from pipelines.sample.city import AgentKind, RoadMap, Signal
from pipelines.sample.geometry import Path

MAX_ACCEL = 4.0  # hard bound of every vehicle's |acceleration|
LANE_CHANGE_S = 4.0
APPROACH_LENGTH = 45.0  # the connector is chosen, and lane changes stop, this far before the stop line
STOP_MARGIN = 1.0  # front bumper stops this far before the stop line
YELLOW_DECEL = 3.0  # a vehicle that would need harder braking than this at yellow goes on
SPLIT_ZONE = 15.0  # connectors leaving the same lane are treated as one lane for this long
LANE_OFFSETS = np.array([rn.lane_offset(i) for i in range(rn.LANES_PER_DIRECTION)])


@dataclass(frozen=True)
class VehicleType:
    kind: AgentKind
    share: float
    length: tuple[float, float]
    width: tuple[float, float]
    height: tuple[float, float]
    speed: tuple[float, float]


VEHICLE_TYPES = (
    VehicleType(AgentKind.CAR, 0.74, (4.3, 5.0), (1.75, 1.95), (1.4, 1.7), (9.5, 13.4)),
    VehicleType(AgentKind.VAN, 0.10, (5.0, 5.6), (1.95, 2.05), (1.9, 2.4), (9.0, 12.5)),
    VehicleType(AgentKind.TRUCK, 0.05, (7.5, 9.5), (2.3, 2.5), (3.0, 3.8), (8.5, 11.0)),
    VehicleType(AgentKind.BUS, 0.04, (11.0, 12.2), (2.5, 2.55), (3.0, 3.3), (8.5, 11.0)),
    VehicleType(AgentKind.CYCLIST, 0.07, (1.7, 1.9), (0.55, 0.7), (1.6, 1.8), (4.0, 6.0)),
)


class Carriageway:
    """A RoadDirection as one continuous reference path, with lane offsets and curvature."""

    def __init__(self, direction: rn.RoadDirection):
        self.direction = direction
        pts = [direction.references[0]] + [r[1:] for r in direction.references[1:]]
        self.path = Path(np.vstack(pts))
        self.length = self.path.length
        lengths = [Path(r).length for r in direction.references]
        self.group_edges = np.concatenate([[0.0], np.cumsum(lengths)])

    def scale(self, u: np.ndarray, lateral: np.ndarray) -> np.ndarray:
        """Metres travelled along a lane per metre of reference coordinate (offset curves on bends)."""
        return 1.0 - np.interp(u, self.path.s, self.path.curvature) * lateral

    def group_at(self, u: float) -> int:
        return int(np.clip(np.searchsorted(self.group_edges, u, side="right") - 1, 0,
                           len(self.direction.group_ids) - 1))

    def lane_id(self, u: float, lane_index: int) -> str:
        return f"{self.direction.group_ids[self.group_at(u)]}_{lane_index}"


class VehicleFleet:
    """State and dynamics of every vehicle; ``step`` advances all of them by ``dt``."""

    def __init__(self, road_map: RoadMap, rng: np.random.Generator, count: int, hosts: int):
        self.map = road_map
        self.rng = rng
        self.ways = [Carriageway(d) for d in rn.road_directions()]
        self.way_by_approach = {w.direction.approach_side: k for k, w in enumerate(self.ways)}
        self.way_by_exit = {w.direction.exit_side: k for k, w in enumerate(self.ways)}
        self.connectors = [lane for lane in road_map.lanes.values() if lane.is_connector]
        self.connector_paths = [Path(c.centerline) for c in self.connectors]
        side_of_group = {w.direction.group_ids[-1]: w.direction.approach_side for w in self.ways}
        self.connector_side = np.array([side_of_group[road_map.lanes[c.predecessors[0]].group_id]
                                        for c in self.connectors])
        self.connector_src_lane = np.array([c.lane_index for c in self.connectors])
        self.connector_exit = np.array([self.way_by_exit[rn.movements(side)[c.turn]]
                                        for c, side in zip(self.connectors, self.connector_side, strict=True)])
        self._init_agents(count, hosts)

    # ----------------------------------------------------------------------------------------- set-up
    def _init_agents(self, count: int, hosts: int) -> None:
        rng = self.rng
        shares = np.array([t.share for t in VEHICLE_TYPES])
        types = rng.choice(len(VEHICLE_TYPES), size=count, p=shares / shares.sum())
        types[:hosts] = 0  # the data-collecting hosts are cars
        types[hosts:hosts + len(VEHICLE_TYPES)] = np.arange(len(VEHICLE_TYPES))  # every type appears
        self.types = types
        self.kind = np.array([VEHICLE_TYPES[t].kind for t in types])
        draw = lambda field: np.array([rng.uniform(*getattr(VEHICLE_TYPES[t], field)) for t in types])  # noqa: E731
        self.length, self.width, self.height, self.v0 = draw("length"), draw("width"), draw("height"), draw("speed")
        self.is_cyclist = self.kind == AgentKind.CYCLIST
        self.is_long = self.length > 6.0
        self.headway = rng.uniform(1.0, 1.5, count)
        self.s0 = rng.uniform(1.8, 2.6, count)
        self.a_max = np.where(self.is_long, 1.2, rng.uniform(1.6, 2.6, count))
        self.b_comf = rng.uniform(1.8, 2.5, count)
        self.lc_rate = np.where(self.is_cyclist | self.is_long, 0.0, rng.uniform(0.005, 0.03, count))
        # Placement: spread over the four carriageways, far from the approaches, at standstill.
        self.on_connector = np.zeros(count, bool)
        self.way = np.zeros(count, int)
        self.u = np.zeros(count)
        self.conn = np.full(count, -1)
        self.s = np.zeros(count)
        self.lane = np.zeros(count, int)
        self.v = np.zeros(count)
        self.acc = np.zeros(count)
        self.lc_from = np.full(count, -1)
        self.lc_t = np.zeros(count)
        self.next_conn = np.full(count, -1)
        self.latch = np.zeros(count, int)  # 0 none, 1 stop, 2 go (yellow decision)
        slots = []
        for k, way in enumerate(self.ways):
            for lane in range(rn.LANES_PER_DIRECTION):
                u = 10.0
                while u < way.length - APPROACH_LENGTH - 15:
                    slots.append((k, lane, u))
                    u += rng.uniform(16.0, 26.0)
        if len(slots) < count:
            raise ValueError(f"{count} vehicles do not fit on the sample city's {len(slots)} lane slots")
        for i, slot in enumerate(rng.choice(len(slots), size=count, replace=False)):
            k, lane, u = slots[slot]
            self.way[i], self.u[i] = k, u
            self.lane[i] = rn.LANES_PER_DIRECTION - 1 if self.is_cyclist[i] else lane  # cyclists keep right
        self._separate_initial_overlaps()

    def _separate_initial_overlaps(self) -> None:
        """Cyclists forced into the outer lane may share a slot spacing that is too short; drop them back."""
        for _ in range(50):
            moved = False
            for k in range(len(self.ways)):
                for lane in range(rn.LANES_PER_DIRECTION):
                    idx = np.flatnonzero((self.way == k) & (self.lane == lane))
                    idx = idx[np.argsort(self.u[idx])]
                    for a, b in zip(idx[:-1], idx[1:], strict=True):
                        need = (self.length[a] + self.length[b]) / 2 + self.s0[a] + 1.0
                        if self.u[b] - self.u[a] < need:
                            self.u[a] = self.u[b] - need
                            moved = True
            if not moved:
                break
        if (self.u < 0).any():
            raise ValueError("too many vehicles for the sample city")

    # ---------------------------------------------------------------------------------------- queries
    def lateral(self) -> np.ndarray:
        """Current lateral offset from the reference line (lane-change profile included)."""
        off = LANE_OFFSETS
        lat = off[self.lane]
        changing = self.lc_from >= 0
        w = 0.5 * (1 - np.cos(np.pi * np.clip(self.lc_t / LANE_CHANGE_S, 0, 1)))
        lat = np.where(changing, off[np.maximum(self.lc_from, 0)] * (1 - w) + off[self.lane] * w, lat)
        return lat

    def poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Box centres (N, 2), yaw (N,) and velocity vectors (N, 2) in the city frame."""
        n = len(self.v)
        pos = np.zeros((n, 2))
        yaw = np.zeros(n)
        lat = self.lateral()
        lat_rate = np.zeros(n)
        changing = self.lc_from >= 0
        off = LANE_OFFSETS
        phase = np.clip(self.lc_t / LANE_CHANGE_S, 0, 1)
        lat_rate[changing] = ((off[self.lane] - off[np.maximum(self.lc_from, 0)]) * 0.5 * np.pi / LANE_CHANGE_S
                              * np.sin(np.pi * phase))[changing]
        for k, way in enumerate(self.ways):
            m = (~self.on_connector) & (self.way == k)
            if m.any():
                p, h = way.path.pose(self.u[m], lat[m])
                pos[m] = p
                yaw[m] = h + np.arctan2(lat_rate[m], np.maximum(self.v[m], 0.5))
        for c, path in enumerate(self.connector_paths):
            m = self.on_connector & (self.conn == c)
            if m.any():
                pos[m], yaw[m] = path.pose(self.s[m])
        vel = self.v[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
        return pos, yaw, vel

    def lane_ids(self) -> list[str]:
        return [self.connectors[self.conn[i]].lane_id if self.on_connector[i]
                else self.ways[self.way[i]].lane_id(self.u[i], self.lane[i]) for i in range(len(self.v))]

    def intersection_clear(self) -> bool:
        """No vehicle on a connector, none committed to enter, none with its rear still in the junction."""
        if self.on_connector.any():
            return False
        road = ~self.on_connector
        if (road & (self.u < self.length / 2 + 0.5)).any():
            return False
        return not (self.latch == 2).any()

    # --------------------------------------------------------------------------------------- dynamics
    def step(self, dt: float, signals: dict[str, Signal]) -> None:
        gap, v_lead = self._leaders()
        self._signal_constraints(signals, gap, v_lead)
        v0 = self._desired_speed()
        acc = self._idm(gap, v_lead, v0)
        # |total acceleration| <= MAX_ACCEL: braking shares the budget with the centripetal part on curves.
        lateral = self.v**2 * np.abs(self._curvature()) + self._lane_change_acceleration()
        brake_limit = np.sqrt(np.maximum(MAX_ACCEL**2 - lateral**2, 0.0)) * 0.95  # margin: finite differences
        acc = np.clip(acc, -brake_limit, np.minimum(self.a_max, MAX_ACCEL))
        acc = np.maximum(acc, -self.v / dt)  # never reverse
        self.acc = acc
        travel = self.v * dt + 0.5 * acc * dt * dt
        self.v = self.v + acc * dt
        self._advance(travel)
        self._lane_changes(dt)

    def _lane_change_acceleration(self) -> np.ndarray:
        """|Lateral acceleration| of the cosine lane-change profile (0 when not changing lanes)."""
        changing = self.lc_from >= 0
        phase = np.clip(self.lc_t / LANE_CHANGE_S, 0, 1)
        peak = rn.LANE_WIDTH / 2 * (np.pi / LANE_CHANGE_S) ** 2
        return np.where(changing, peak * np.abs(np.cos(np.pi * phase)), 0.0)

    def _curvature(self) -> np.ndarray:
        """Signed curvature of each vehicle's path at its position (lane offset included)."""
        kappa = np.zeros(len(self.v))
        lat = self.lateral()
        for k, way in enumerate(self.ways):
            m = ~self.on_connector & (self.way == k)
            if m.any():
                ref = np.interp(self.u[m], way.path.s, way.path.curvature)
                kappa[m] = ref / (1.0 - ref * lat[m])
        for c, path in enumerate(self.connector_paths):
            m = self.on_connector & (self.conn == c)
            if m.any():
                kappa[m] = np.interp(self.s[m], path.s, path.curvature)
        return kappa

    def _idm(self, gap: np.ndarray, v_lead: np.ndarray, v0: np.ndarray) -> np.ndarray:
        """IDM+ (Schakel et al. 2010): the free-road and interaction terms as a minimum, not a sum."""
        v = self.v
        dv = v - v_lead
        s_star = self.s0 + np.maximum(0.0, v * self.headway + v * dv / (2 * np.sqrt(self.a_max * self.b_comf)))
        free = 1 - (v / np.maximum(v0, 0.1)) ** 4
        interaction = 1 - (s_star / np.maximum(gap, 0.1)) ** 2
        return self.a_max * np.minimum(free, interaction)

    def _desired_speed(self) -> np.ndarray:
        """Own desired speed, capped by the lane's limit and by a comfortable slow-down before turns."""
        v0 = self.v0.copy()
        for i in np.flatnonzero(self.on_connector):
            v0[i] = min(v0[i], self.connectors[self.conn[i]].speed_limit_mps)
        for i in np.flatnonzero(~self.on_connector & (self.next_conn >= 0)):
            way = self.ways[self.way[i]]
            limit = self.connectors[self.next_conn[i]].speed_limit_mps
            dist = max(0.0, way.length - self.u[i] - 2.0)
            v0[i] = min(v0[i], np.sqrt(limit**2 + 2 * 1.5 * dist))
        return v0

    def _occupancy(self) -> np.ndarray:
        occ = 1 << self.lane
        return np.where(self.lc_from >= 0, occ | (1 << np.maximum(self.lc_from, 0)), occ)

    def _leaders(self) -> tuple[np.ndarray, np.ndarray]:
        """Bumper-to-bumper gap and speed of each vehicle's leader (inf / own speed when free)."""
        n = len(self.v)
        gap = np.full(n, np.inf)
        v_lead = self.v.copy()
        occ = self._occupancy()
        lat = self.lateral()
        half = self.length / 2
        for k, way in enumerate(self.ways):
            idx = np.flatnonzero(~self.on_connector & (self.way == k))
            if len(idx) == 0:
                continue
            du = self.u[idx][None, :] - self.u[idx][:, None]
            share = (occ[idx][:, None] & occ[idx][None, :]) != 0
            du = np.where((du > 0) & share, du, np.inf)
            j = np.argmin(du, axis=1)
            best = du[np.arange(len(idx)), j]
            scale = way.scale(self.u[idx], lat[idx])
            g = best * scale - half[idx] - half[idx[j]]
            found = np.isfinite(best)
            gap[idx[found]] = g[found]
            v_lead[idx[found]] = self.v[idx[j[found]]]
        # Look-ahead across the intersection for vehicles near the end of their carriageway.
        for i in np.flatnonzero(~self.on_connector & (self.next_conn >= 0)):
            way = self.ways[self.way[i]]
            to_end = way.length - self.u[i]
            if to_end - half[i] > gap[i]:
                continue
            g, vl = self._ahead_on_connector(i, self.next_conn[i], 0.0)
            g += to_end - half[i]
            if g < gap[i]:
                gap[i], v_lead[i] = g, vl
        for i in np.flatnonzero(self.on_connector):
            g, vl = self._ahead_on_connector(i, self.conn[i], self.s[i])
            g -= half[i]
            if g < gap[i]:
                gap[i], v_lead[i] = g, vl
        return gap, v_lead

    def _ahead_on_connector(self, i: int, c: int, s_from: float) -> tuple[float, float]:
        """Distance from arc length ``s_from`` on connector ``c`` to the rear of the next vehicle ahead."""
        best, v_best = np.inf, float(self.v[i])
        siblings = np.flatnonzero((self.connector_side == self.connector_side[c])
                                  & (self.connector_src_lane == self.connector_src_lane[c]))
        for j in np.flatnonzero(self.on_connector):
            if j == i or self.conn[j] not in siblings:
                continue
            if self.conn[j] != c and self.s[j] > SPLIT_ZONE + self.length[j] / 2:
                continue
            d = self.s[j] - s_from - self.length[j] / 2
            if self.s[j] > s_from and d < best:
                best, v_best = d, float(self.v[j])
        if np.isfinite(best):
            return best, v_best
        # Nothing on the connector: the last vehicle to have entered the exit lane.
        exit_way = self.connector_exit[c]
        exit_lane = self.connectors[c].lane_index
        remaining = self.connector_paths[c].length - s_from
        m = ~self.on_connector & (self.way == exit_way) & ((self._occupancy() & (1 << exit_lane)) != 0)
        for j in np.flatnonzero(m):
            d = remaining + self.u[j] - self.length[j] / 2
            if d < best:
                best, v_best = d, float(self.v[j])
        return best, v_best

    def _signal_constraints(self, signals: dict[str, Signal], gap: np.ndarray, v_lead: np.ndarray) -> None:
        """Stop lines act as standing obstacles at red, and at yellow for vehicles that can stop comfortably."""
        for i in np.flatnonzero(~self.on_connector & (self.next_conn >= 0)):
            way = self.ways[self.way[i]]
            to_line = way.length - self.u[i] - self.length[i] / 2 - STOP_MARGIN
            state = signals[self.connectors[self.next_conn[i]].signal_id]
            if state == Signal.GREEN:
                self.latch[i] = 0
                continue
            if self.latch[i] == 0 or (state == Signal.RED and self.latch[i] == 2):
                # Decide at yellow (comfortable braking) and re-check at red (hard braking).
                limit = YELLOW_DECEL if state == Signal.YELLOW else MAX_ACCEL
                can_stop = to_line > 0 and self.v[i] ** 2 / (2 * to_line) <= limit
                self.latch[i] = 1 if can_stop else 2
            if self.latch[i] == 1 and to_line < gap[i]:
                gap[i], v_lead[i] = max(to_line, 0.0), 0.0

    def _advance(self, travel: np.ndarray) -> None:
        lat = self.lateral()
        for i in range(len(self.v)):
            if self.on_connector[i]:
                self.s[i] += travel[i]
                length = self.connector_paths[self.conn[i]].length
                if self.s[i] >= length:
                    c = self.conn[i]
                    self.on_connector[i] = False
                    self.way[i] = self.connector_exit[c]
                    self.lane[i] = self.connectors[c].lane_index
                    self.u[i] = self.s[i] - length
                    self.conn[i] = -1
                continue
            way = self.ways[self.way[i]]
            self.u[i] += travel[i] / way.scale(self.u[i], lat[i])
            if self.next_conn[i] < 0 and self.u[i] > way.length - APPROACH_LENGTH:
                self.next_conn[i] = self._choose_connector(i)
            if self.u[i] >= way.length:
                self.on_connector[i] = True
                self.conn[i] = self.next_conn[i]
                self.s[i] = self.u[i] - way.length
                self.next_conn[i] = -1
                self.latch[i] = 0
                self.lc_from[i] = -1

    def _choose_connector(self, i: int) -> int:
        side = self.ways[self.way[i]].direction.approach_side
        options = [c for c, conn in enumerate(self.connectors)
                   if self.connector_side[c] == side and self.connector_src_lane[c] == self.lane[i]
                   and (conn.turn == "straight" or not self.is_long[i])
                   and not (self.is_cyclist[i] and conn.turn == "left")]
        return int(self.rng.choice(options))

    def _lane_changes(self, dt: float) -> None:
        changing = self.lc_from >= 0
        self.lc_t[changing] += dt
        done = changing & (self.lc_t >= LANE_CHANGE_S)
        self.lc_from[done] = -1
        candidates = np.flatnonzero(~self.on_connector & ~changing & (self.next_conn < 0)
                                    & (self.rng.random(len(self.v)) < self.lc_rate * dt))
        for i in candidates:
            way = self.ways[self.way[i]]
            if self.u[i] > way.length - APPROACH_LENGTH - LANE_CHANGE_S * self.v[i] or self.v[i] < 3.0:
                continue
            target = 1 - self.lane[i]
            if self._target_gap_ok(i, target):
                self.lc_from[i] = self.lane[i]
                self.lane[i] = target
                self.lc_t[i] = 0.0

    def _target_gap_ok(self, i: int, target: int) -> bool:
        occ = self._occupancy()
        same = np.flatnonzero(~self.on_connector & (self.way == self.way[i]) & ((occ & (1 << target)) != 0))
        for j in same:
            d = self.u[j] - self.u[i]
            clearance = abs(d) - (self.length[i] + self.length[j]) / 2
            if d >= 0 and clearance < max(10.0, 1.2 * self.v[i]):
                return False
            if d < 0 and clearance < max(12.0, 1.8 * self.v[j]):
                return False
        return True

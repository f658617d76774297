"""nuPlan's CLS-R agents (``simulation.reactive_model: lane_graph``): the devkit's ``IDMAgents`` observation
(nuplan/planning/simulation/observation/idm_agents.py) over a scene's live arrays and its map as a ``ShapelyMap``.
Vehicles are driven by IDM along lane-graph paths at the lane's speed limit; pedestrians and static objects replay
the log. Written from the devkit's rules, each function citing the one it follows (files under
nuplan/planning/simulation/observation/idm/):

- who becomes an agent (``build_idm_agents_on_map_rails``, idm_agents_builder.py): the vehicles of the simulation's
  first frame whose centre lies in a lane, or in an intersection and a connector (``get_starting_segment``: the
  edge whose baseline's nearest pose has the closest heading), snapped onto that baseline, dropped when the snapped
  box meets the ego's, an open-loop object's or an agent placed before it; speed: the logged one along the path;
  target speed: the edge's speed limit, else ``target_velocity``.
- route (``IDMAgent.plan_route``, idm_agent.py): while less than ``minimum_path_length`` + target speed x headway
  is left, the path is extended by the outgoing edge of lowest |curvature| at its start (the devkit's 3-point
  estimate 2 m apart, ``estimate_curvature_along_path``) among those the lights allow (an edge with a light only
  when green, one without unless red), the path restarting at the agent (progress 0).
- leader (``IDMAgentManager.propagate_agents``, idm_agent_manager.py): the occupancy map holds the ego's box, the
  open-loop objects of the next frame and every agent's projected footprint (``IDMAgent.projected_footprint``: its
  box with the path over its length and speed x headway ahead, so gaps are counted from there); among the entries
  meeting the path ahead buffered by half the agent's width (flat caps) and the stop lines of red connectors on its
  route, the one nearest the agent's entry leads, with its speed projected on the agent's heading (0 for stop lines
  and open-loop objects); none: the path's end, less half the agent's length. Agents are stepped one after the
  other, each seeing the footprints of those stepped before it this frame, as the devkit's loop does.
- motion (``IDMAgent.propagate``; ``IDMPolicy.solve_forward_euler_idm_policy``, idm_policy.py): the target speed
  becomes the route's last edge's limit where it has one; one forward-Euler step of ``idm_model_acceleration``
  (the IDM planner's), the acceleration clipped to [-decel_max, accel_max], the speed to >= 0.
- range (``_filter_agents_out_of_range``): before each step, agents whose centre is over ``radius`` from the ego's
  are removed for good.

Where the arrays differ from the devkit's observation (docs/paper-notes.md, "CLS-R agents"):
- An agent lives as long as the devkit's (the whole scene, or until out of range), beyond its logged track: the
  track gets a row in every frame of the simulation (``with_rows``), so features, metrics and renders see it
  wherever it is. The vehicles that are no agent (first seen after the start, off the lanes, or snapped onto
  another box) and the cyclists (neither agent nor open-loop type in the devkit) leave the scene from the start.
- Stop lines are not in the shards: a red connector's first metre (its polygon within 1 m of its baseline's start)
  stands in for its stop line.
- Lights are those of the scene's nearby lanes (``LaneMap.scene_lane_ids``): a lit edge outside them is never
  green. Headings are compared wrapped to [-pi, pi] (the devkit compares raw differences).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np
import shapely

from core.geometry import wrap_to_pi
from core.scene import Category, SceneArrays
from modules.metrics.nuplan.trace import box_polygons
from pipelines.closed_loop.idm_planner import idm_model_acceleration
from pipelines.closed_loop.lane_map import GREEN, RED, LaneMap
from pipelines.closed_loop.lane_route import join_centrelines

CURVATURE_STEP_M = 2.0  # NuPlanPolylineMapObject's distance_for_curvature_estimation
STOP_LINE_M = 1.0  # how much of a red connector's start stands in for its stop line
REPLACED = (Category.VEHICLE, Category.CYCLIST)  # agent rows that are IDM agents or leave the scene


@dataclass(frozen=True)
class IDMAgentsConfig:
    """The devkit's CLS-R observation parameters, its defaults (nuplan/planning/script/config/simulation/
    observation/idm_agents_observation.yaml); the route's length ``max_route_len`` is ``IDMAgent``'s default."""

    target_velocity: float = 10.0  # m/s, where the edge has no speed limit
    min_gap_to_lead_agent: float = 1.0  # m
    headway_time: float = 1.5  # s
    accel_max: float = 1.0  # m/s^2
    decel_max: float = 2.0  # m/s^2, positive
    minimum_path_length: float = 20.0  # m of path kept ahead
    radius: float = 100.0  # m around the ego's centre, beyond which an agent is removed
    max_route_len: int = 5  # edges the route remembers (the red connectors looked for)


def curvature_at_start(line: shapely.LineString) -> float:
    """|curvature| of a baseline at arc length 0 (``estimate_curvature_along_path`` and ``compute_curvature``,
    nuplan/common/maps/nuplan_map/utils.py): the circle through the points at 0, 2 and 4 m (0, L/2 and L on a line
    shorter than 4 m), 0 where they are almost aligned."""
    step = line.length / 2 if line.length < 2 * CURVATURE_STEP_M else CURVATURE_STEP_M
    p = np.array([np.asarray(line.interpolate(s).coords[0])[:2] for s in (0.0, step, 2 * step)])
    a, b, c = np.linalg.norm(p[1] - p[0]), np.linalg.norm(p[2] - p[1]), np.linalg.norm(p[0] - p[2])
    surface_2 = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c))
    if surface_2 < 1e-6 or np.isclose(a * b * c, 0.0):
        return 0.0
    return float(np.sqrt(surface_2) / (a * b * c))


class _Agent:
    """One IDM agent (``IDMAgent``): its track slot, route, path (points, arc length, heading), progress along the
    path, speed, box size and target speed."""

    def __init__(self, track: int, edge: str, points: np.ndarray, progress: float, speed: float, length: float,
                 width: float, target: float, max_route_len: int) -> None:
        self.track, self.route = track, deque([edge], maxlen=max_route_len)
        self.xy, self.arc, self.heading, _ = join_centrelines([points])
        self.progress, self.speed, self.length, self.width, self.target = progress, speed, length, width, target

    def pose(self) -> np.ndarray:
        """x, y, heading at the progress clamped to the path (``_get_bounded_progress``)."""
        s = min(max(self.progress, 0.0), self.arc[-1])
        return np.array([np.interp(s, self.arc, self.xy[:, 0]), np.interp(s, self.arc, self.xy[:, 1]),
                         np.interp(s, self.arc, self.heading)])

    def box(self) -> np.ndarray:
        return np.array([*self.pose(), self.length, self.width])

    def to_go(self) -> float:
        """Progress left to the path's end (``get_progress_to_go``, from the unclamped progress)."""
        return float(self.arc[-1] - self.progress)

    def trimmed(self, s0: float, s1: float) -> np.ndarray:
        """The path's points between arc lengths s0 < s1 (clamped), the ends interpolated (``trim_path``)."""
        s0, s1 = np.clip([s0, s1], 0.0, self.arc[-1])
        inner = self.xy[(self.arc > s0) & (self.arc < s1)]
        ends = np.column_stack([np.interp([s0, s1], self.arc, self.xy[:, i]) for i in range(2)])
        return np.concatenate([ends[:1], inner, ends[1:]])

    def corridor(self) -> shapely.Geometry:
        """The path ahead buffered by half the width with flat caps (``propagate_agents``' query)."""
        return _buffer(self.trimmed(self.progress, self.arc[-1]), self.width / 2)

    def footprint(self, headway: float) -> shapely.Geometry:
        """``projected_footprint``: the box with the path from its rear to speed x headway past its front."""
        s = float(np.clip(self.progress, 0.0, self.arc[-1]))
        path = self.trimmed(s - self.length / 2, s + self.length / 2 + self.speed * headway)
        return shapely.union(_buffer(path, self.width / 2), box_polygons(self.box()))

    def extend(self, edge: str, points: np.ndarray) -> None:
        """Append an edge: the path to go and its baseline, progress back to 0 (``plan_route``)."""
        self.route.append(edge)
        ahead = self.trimmed(self.progress, self.arc[-1])
        self.xy, self.arc, self.heading, _ = join_centrelines([ahead, points])
        self.progress = 0.0


def _buffer(points: np.ndarray, half_width: float) -> shapely.Geometry:
    """A polyline buffered with flat caps; empty where it has no length."""
    if len(points) < 2 or (np.abs(points - points[0]) < 1e-9).all():
        return shapely.Polygon()
    return shapely.buffer(shapely.LineString(points), half_width, cap_style="flat")


class IDMAgents:
    """The lane-graph IDM agents of one scene (see the module docstring): built on the scene's arrays at the
    simulation's ``start`` with the ego's footprint ``ego_box`` (x, y, yaw, length, width) and speed there, stepped
    to ``end``; ``lane_ids`` are the map ids of the scene's nearby lanes (its lights)."""

    def __init__(self, scene: SceneArrays, lane_map: LaneMap, lane_ids: np.ndarray, start: int, end: int,
                 frame_s: float, ego_box: np.ndarray, ego_speed: float,
                 cfg: IDMAgentsConfig = IDMAgentsConfig()) -> None:
        self.map, self.lane_ids, self.start, self.end, self.frame_s, self.cfg = \
            lane_map, lane_ids, start, end, frame_s, cfg
        self._stop_lines: dict[str, shapely.Geometry] = {}
        self.agents: list[_Agent] = []
        placed = [box_polygons(ego_box), *self._open_loop(scene, start)]
        rows = scene.slot[start]
        for k in np.flatnonzero(rows >= 0):
            row = rows[k]
            if scene.agent_category[row] != Category.VEHICLE:
                continue
            agent = self._snapped(scene, int(k), int(row), ego_speed)
            if agent is None:
                continue
            polygon = box_polygons(agent.box())
            if shapely.intersects(polygon, np.array(placed, object)).any():
                continue
            placed.append(polygon)
            self.agents.append(agent)
        self.tracks = [a.track for a in self.agents]  # every track made an agent (the rows with_rows adds)
        self.occupancy = {a.track: box_polygons(a.box()) for a in self.agents}

    def _snapped(self, scene: SceneArrays, k: int, row: int, ego_speed: float) -> _Agent | None:
        """``get_starting_segment`` and the snap: the agent on the edge under its centre with the closest heading,
        None off the lanes and intersections."""
        m = self.map.map_api
        centre, yaw = scene.agent_xy[row], float(scene.agent_yaw[row])
        under = m.containing_any(centre)
        edges = [e for e in under if not m.is_connector(e)]
        if not edges and m.in_intersection(centre)[0]:
            edges = [e for e in under if m.is_connector(e)]
        if not edges:
            return None
        point = shapely.Point(*centre)
        best = None
        for edge in edges:
            line = m.baseline(edge)
            points = np.asarray(line.coords)[:, :2]
            progress = float(line.project(point))
            _, arc, heading, _ = join_centrelines([points])
            difference = abs(wrap_to_pi(np.interp(progress, arc, heading) - yaw))
            if best is None or difference < best[0]:
                best = (difference, edge, points, progress)
        _, edge, points, progress = best
        velocity = scene.agent_velocity[row]
        speed = ego_speed if np.isnan(velocity).any() else float(np.hypot(*velocity))
        length, width = (float(v) for v in scene.agent_extent[row])
        return _Agent(k, edge, points, progress, speed, length, width,
                      m.speed_limit(edge) or self.cfg.target_velocity, self.cfg.max_route_len)

    @staticmethod
    def _open_loop(scene: SceneArrays, t: int) -> list[shapely.Geometry]:
        """Boxes of the open-loop objects at frame t: the pedestrians and the static objects, as logged."""
        rows = scene.slot[t][scene.slot[t] >= 0]
        rows = rows[scene.agent_category[rows] == Category.PEDESTRIAN]
        statics = scene.static_rows(t)
        boxes = np.concatenate([
            np.column_stack([scene.agent_xy[rows], scene.agent_yaw[rows], scene.agent_extent[rows]]),
            np.column_stack([scene.static_xy[statics], scene.static_yaw[statics], scene.static_extent[statics]])])
        return list(box_polygons(boxes.reshape(-1, 5)))

    def with_rows(self, scene: SceneArrays) -> SceneArrays:
        """The scene as the agents need it: every agent's track with a row in each frame from the start to the
        end (rows appended where the log has none: its logged box size and category), none after; the other
        vehicles and the cyclists without rows from the start on."""
        slot = scene.slot.copy()
        later = slot[self.start:]
        category = np.where(later >= 0, scene.agent_category[np.maximum(later, 0)], -1)
        replaced = np.isin(category, REPLACED).any(axis=0)
        replaced[self.tracks] = False
        slot[self.start:, replaced] = -1
        source = []
        for k in self.tracks:
            missing = self.start + np.flatnonzero(slot[self.start: self.end, k] < 0)
            slot[missing, k] = len(scene.agent_xy) + len(source) + np.arange(len(missing))
            source += [slot[self.start, k]] * len(missing)
            slot[self.end:, k] = -1
        source = np.asarray(source, np.int64)
        grown = {name: np.concatenate([getattr(scene, name), getattr(scene, name)[source]])
                 for name in ("agent_xy", "agent_yaw", "agent_velocity", "agent_category", "agent_extent")}
        out = replace(scene, slot=slot, **grown)
        self._write(out, self.start)
        return out

    def _write(self, scene: SceneArrays, t: int) -> None:
        """The agents' poses and velocities into the scene's rows of frame t."""
        for agent in self.agents:
            row = scene.slot[t, agent.track]
            pose = agent.pose()
            scene.agent_xy[row], scene.agent_yaw[row] = pose[:2], pose[2]
            scene.agent_velocity[row] = agent.speed * np.array([np.cos(pose[2]), np.sin(pose[2])])

    def _stop_line(self, edge: str) -> shapely.Geometry:
        """A red connector's stand-in stop line: its polygon within ``STOP_LINE_M`` of its baseline's start."""
        if edge not in self._stop_lines:
            lane = self.map.map_api.lanes[edge]
            start = shapely.Point(lane.baseline.coords[0])
            self._stop_lines[edge] = shapely.intersection(lane.polygon, start.buffer(STOP_LINE_M))
        return self._stop_lines[edge]

    def _allowed(self, edge: str, green: set[str], red: set[str]) -> bool:
        """``plan_route``'s light rule: a lit edge only when green, any other unless red."""
        return edge in green if edge in self.map.has_light else edge not in red

    def _plan_route(self, agent: _Agent, green: set[str], red: set[str]) -> None:
        """``IDMAgent.plan_route``: extend by the allowed outgoing edge of lowest |curvature| while the path left
        is short."""
        m = self.map.map_api
        while agent.to_go() < self.cfg.minimum_path_length + agent.target * self.cfg.headway_time:
            options = [e for e in m.outgoing(agent.route[-1]) if self._allowed(e, green, red)]
            if not options:
                return
            edge = options[int(np.argmin([curvature_at_start(m.baseline(e)) for e in options]))]
            agent.extend(edge, np.asarray(m.baseline(edge).coords)[:, :2])

    def step(self, scene: SceneArrays, t: int, ego_box: np.ndarray, ego_speed: float) -> list[int]:
        """Advance the agents from frame t to t + 1 given the ego's footprint (x, y, yaw, length, width) and speed
        at t, and write them into the scene's rows of frame t + 1; returns the tracks removed (out of range), whose
        rows from t + 1 on the scene no longer has."""
        cfg = self.cfg
        distance = np.array([np.hypot(*(a.pose()[:2] - ego_box[:2])) for a in self.agents]).reshape(-1)
        removed = [a.track for a, d in zip(self.agents, distance, strict=True) if d > cfg.radius]
        self.agents = [a for a, d in zip(self.agents, distance, strict=True) if d <= cfg.radius]
        for k in removed:
            del self.occupancy[k]
            scene.slot[t + 1:, k] = -1
        lights = scene.light_onehot[min(t + 1, scene.num_frames - 1)]
        green, red = set(self.lane_ids[lights[:, GREEN] > 0]), set(self.lane_ids[lights[:, RED] > 0])
        fixed = np.array([box_polygons(ego_box), *self._open_loop(scene, min(t + 1, scene.num_frames - 1))], object)
        # the agents' poses, speeds and occupancy entries, each updated once the agent has moved (the devkit's loop)
        pose = np.array([a.pose() for a in self.agents]).reshape(-1, 3)
        speed = np.array([a.speed for a in self.agents])
        entry = np.array([self.occupancy[a.track] for a in self.agents], object)
        for i, agent in enumerate(self.agents):
            self._plan_route(agent, green, red)
            heading = agent.pose()[2]
            others = np.arange(len(self.agents)) != i
            stops = [self._stop_line(e) for e in agent.route if e in red and self.map.map_api.is_connector(e)]
            entries = np.concatenate([fixed, entry[others], np.array(stops, object)])
            # each entry's speed along the agent's heading: the ego's and the agents' projected, else 0
            along = np.concatenate([[ego_speed * np.cos(ego_box[2] - heading)], np.zeros(len(fixed) - 1),
                                    speed[others] * np.cos(pose[others, 2] - heading), np.zeros(len(stops))])
            hit = np.flatnonzero(shapely.intersects(entries, agent.corridor()))
            if len(hit):
                gaps = shapely.distance(entry[i], entries[hit])
                nearest = int(np.argmin(gaps))
                gap, lead_speed = float(gaps[nearest]), float(along[hit[nearest]])
            else:  # free road: the path's end, less half the agent's length
                gap, lead_speed = agent.to_go() - agent.length / 2, 0.0
            self._propagate(agent, gap, lead_speed)
            pose[i], speed[i] = agent.pose(), agent.speed
            entry[i] = self.occupancy[agent.track] = agent.footprint(cfg.headway_time)
        if t + 1 < self.end:
            self._write(scene, t + 1)
        return removed

    def _propagate(self, agent: _Agent, gap: float, lead_speed: float) -> None:
        """``IDMAgent.propagate``: the route's last edge's limit as the target, one forward-Euler IDM step."""
        limit = self.map.map_api.speed_limit(agent.route[-1])
        if limit is not None and limit > 0.0:
            agent.target = limit
        accel = float(idm_model_acceleration(np.float64(agent.speed), np.float64(lead_speed), np.float64(gap),
                                             np.float64(agent.target), self.cfg))
        agent.progress += self.frame_s * agent.speed
        agent.speed = max(agent.speed + self.frame_s * float(np.clip(accel, -self.cfg.decel_max,
                                                                     self.cfg.accel_max)), 0.0)

"""The simulated city: what the simulation produces and both dataset writers consume.

Everything here is in the *city frame*: metres, x east, y north, right-hand traffic. The writers place the
city in each dataset's own world frame (Lyft world / ECEF, nuPlan UTM) so the simulation never needs to know
about datasets.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class Signal(IntEnum):
    """Traffic-light colour of one signal head at one simulation step."""

    GREEN = 0
    YELLOW = 1
    RED = 2


class AgentKind(IntEnum):
    """What an agent is; writers map this onto their dataset's label vocabulary."""

    CAR = 0
    VAN = 1
    TRUCK = 2
    BUS = 3
    CYCLIST = 4
    PEDESTRIAN = 5
    UNKNOWN = 6  # low-confidence detections, as real perception stacks produce


@dataclass(frozen=True)
class Lane:
    """A lane (or a lane connector inside the intersection) with its geometry and graph links.

    ``centerline``, ``left_boundary`` and ``right_boundary`` are (N, 2) polylines ordered in the driving
    direction. Boundaries shared by two adjacent lanes carry the same id in ``boundaries`` of the map.
    """

    lane_id: str
    centerline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    left_boundary_id: str
    right_boundary_id: str
    successors: tuple[str, ...]
    predecessors: tuple[str, ...]
    left_neighbour: str | None  # same-direction lane to the left; lane changes allowed into it
    right_neighbour: str | None
    speed_limit_mps: float
    group_id: str  # lanes side by side in one direction of one road (nuPlan lane group, Lyft segment)
    lane_index: int  # 0 = leftmost lane of the group
    is_connector: bool = False  # True inside the intersection
    turn: str = "none"  # connectors: "left", "straight", "right"; road lanes: "none"
    signal_id: str | None = None  # traffic light governing this approach lane or connector
    can_have_parked_cars: bool = False


@dataclass(frozen=True)
class Crosswalk:
    crosswalk_id: str
    polygon: np.ndarray  # (N, 2) exterior ring, not closed
    signal_id: str | None  # the traffic light whose pedestrian phase governs it


@dataclass(frozen=True)
class TrafficLight:
    """One signal head controlling one intersection approach."""

    signal_id: str
    position: np.ndarray  # (2,) where the head stands (near the stop line)
    stop_line: np.ndarray  # (2, 2) segment across the approach lanes
    approach_lane_ids: tuple[str, ...]
    connector_ids: tuple[str, ...]


@dataclass(frozen=True)
class RoadMap:
    """The static city: lane graph plus the areas the nuPlan map layers need."""

    lanes: dict[str, Lane]
    boundaries: dict[str, np.ndarray]  # id -> (N, 2) polyline
    crosswalks: dict[str, Crosswalk]
    traffic_lights: dict[str, TrafficLight]
    intersections: dict[str, np.ndarray]  # id -> (N, 2) polygon ring
    road_segments: dict[str, np.ndarray]  # drivable road areas outside intersections
    carpark_areas: dict[str, np.ndarray]  # parking strips beside the curved roads
    walkways: dict[str, np.ndarray]  # sidewalk polygons


@dataclass(frozen=True)
class Tracks:
    """Every agent's state at every simulation step (fixed step ``dt``).

    ``present`` is False where an agent is not detected (UNKNOWN detections flicker); states there are
    still finite so interpolation stays well defined.
    """

    dt: float
    position: np.ndarray  # (S, N, 2) float64, box centre
    yaw: np.ndarray  # (S, N) float64, radians CCW from +x, unwrapped over time
    velocity: np.ndarray  # (S, N, 2) float64
    present: np.ndarray  # (S, N) bool
    kind: np.ndarray  # (N,) AgentKind values
    extent: np.ndarray  # (N, 3) float32 length, width, height
    parked: np.ndarray  # (N,) bool
    confidence: np.ndarray  # (N,) float32 detection confidence in (0, 1]

    @property
    def num_steps(self) -> int:
        return self.position.shape[0]

    @property
    def num_agents(self) -> int:
        return self.position.shape[1]

    @property
    def duration(self) -> float:
        return (self.num_steps - 1) * self.dt

    def sample(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """States at arbitrary times (s) by linear interpolation between steps.

        At 20 Hz the error of linear interpolation is below a * dt^2 / 8 = 1.3 mm for |a| <= 4 m/s^2, so
        writers can use jittered sensor clocks. Returns position (M, N, 2), yaw (M, N), velocity (M, N, 2),
        present (M, N) (nearest step).
        """
        times = np.asarray(times, dtype=np.float64)
        if times.min() < 0 or times.max() > self.duration + 1e-9:
            raise ValueError(f"times outside the simulated span [0, {self.duration:.2f}] s")
        u = np.clip(times / self.dt, 0, self.num_steps - 1)
        i0 = np.minimum(np.floor(u).astype(np.int64), self.num_steps - 2)
        w = (u - i0)[:, None]
        pos = self.position[i0] * (1 - w[..., None]) + self.position[i0 + 1] * w[..., None]
        yaw = self.yaw[i0] * (1 - w) + self.yaw[i0 + 1] * w
        vel = self.velocity[i0] * (1 - w[..., None]) + self.velocity[i0 + 1] * w[..., None]
        present = self.present[np.rint(u).astype(np.int64)]
        return pos, yaw, vel, present


@dataclass(frozen=True)
class HostDrive:
    """A span of time in which one simulated vehicle is the data-collecting ego (an AV of the fleet)."""

    agent_index: int
    start_s: float
    end_s: float


@dataclass(frozen=True)
class SimulatedCity:
    """Map, signal timeline and agent tracks of one simulation run; input of every writer."""

    seed: int
    road_map: RoadMap
    signal_ids: tuple[str, ...]
    signal_states: np.ndarray  # (S, num_signals) Signal values, same steps as tracks
    pedestrian_walk: np.ndarray  # (S,) bool: the all-red pedestrian phase is on
    tracks: Tracks
    hosts: tuple[HostDrive, ...]
    meta: dict = field(default_factory=dict)

    def signal_state_at(self, times: np.ndarray) -> np.ndarray:
        """Signal colours (M, num_signals) at arbitrary times: the state of the step in effect (zero-order hold)."""
        idx = np.clip(np.floor(np.asarray(times) / self.tracks.dt + 1e-9).astype(np.int64), 0,
                      self.tracks.num_steps - 1)
        return self.signal_states[idx]

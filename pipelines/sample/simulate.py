"""Run the sample city once: signals, vehicles, pedestrians and static agents stepped together at 20 Hz."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from pipelines.sample.city import AgentKind, HostDrive, SimulatedCity, Tracks
from pipelines.sample.pedestrians import Crossers, Walkers
from pipelines.sample.road_network import build_road_map
from pipelines.sample.signals import PHASES, SIGNAL_IDS, SignalController, SignalTiming
from pipelines.sample.street_objects import flicker, parked_cars, unknown_objects
from pipelines.sample.vehicles import VehicleFleet

DT = 0.05


@dataclass(frozen=True)
class CitySimulationConfig:
    seed: int = 0
    duration_s: float = 260.0
    warmup_s: float = 30.0  # simulated before the first recorded step, so traffic is in motion
    vehicles: int = 42
    hosts: int = 6
    walker_spacing_m: float = 32.0


def simulate(config: CitySimulationConfig, progress: bool = False) -> SimulatedCity:
    """Simulate the city; the tracks start after the warm-up and last ``duration_s``."""
    rng = np.random.default_rng(config.seed)
    road_map = build_road_map()
    controller = SignalController(SignalTiming(), start_phase=int(rng.integers(len(PHASES))))
    fleet = VehicleFleet(road_map, rng, config.vehicles, config.hosts)
    walkers = Walkers(rng, config.walker_spacing_m)
    crossers = Crossers(rng)
    parked = parked_cars(rng)
    unknown = unknown_objects(rng)

    warm = int(round(config.warmup_s / DT))
    steps = int(round(config.duration_s / DT)) + 1
    moving = len(fleet.v) + len(walkers.s) + len(crossers.v0)
    pos = np.zeros((steps, moving, 2))
    yaw = np.zeros((steps, moving))
    vel = np.zeros((steps, moving, 2))
    signal_states = np.zeros((steps, len(SIGNAL_IDS)), np.int8)
    walk = np.zeros(steps, bool)
    for t in tqdm(range(warm + steps), desc="simulating city", unit="step", disable=not progress):
        if t >= warm:
            k = t - warm
            parts = [fleet.poses(), walkers.poses(), crossers.poses()]
            pos[k] = np.concatenate([p[0] for p in parts])
            yaw[k] = np.concatenate([p[1] for p in parts])
            vel[k] = np.concatenate([p[2] for p in parts])
            states = controller.states()
            signal_states[k] = [states[s] for s in SIGNAL_IDS]
            walk[k] = controller.walk_on
        states = controller.states()
        fleet.step(DT, states)
        walkers.step(DT)
        crossers.step(DT, controller.walk_time_left())
        controller.step(DT, fleet.intersection_clear(), crossers.clear)

    n_static = len(parked.length) + len(unknown.length)
    static_pos = np.concatenate([parked.position, unknown.position])
    static_yaw = np.concatenate([parked.yaw, unknown.yaw])
    present = np.ones((steps, moving + n_static), bool)
    present[:, moving + len(parked.length):] = flicker(rng, steps, len(unknown.length))
    kinds = np.concatenate([
        fleet.kind,
        np.full(len(walkers.s) + len(crossers.v0), AgentKind.PEDESTRIAN),
        np.full(len(parked.length), AgentKind.CAR),
        np.full(len(unknown.length), AgentKind.UNKNOWN),
    ]).astype(np.int8)
    extent = np.concatenate([
        np.stack([fleet.length, fleet.width, fleet.height], 1),
        np.stack([walkers.length, walkers.width, walkers.height], 1),
        np.stack([crossers.length, crossers.width, crossers.height], 1),
        np.stack([parked.length, parked.width, parked.height], 1),
        np.stack([unknown.length, unknown.width, unknown.height], 1),
    ]).astype(np.float32)
    n = moving + n_static
    confidence = np.ones(n, np.float32)
    confidence[kinds == AgentKind.UNKNOWN] = rng.uniform(0.05, 0.4, int((kinds == AgentKind.UNKNOWN).sum()))
    confidence[kinds != AgentKind.UNKNOWN] = rng.uniform(0.8, 1.0, int((kinds != AgentKind.UNKNOWN).sum()))
    tracks = Tracks(
        dt=DT,
        position=np.concatenate([pos, np.broadcast_to(static_pos, (steps, n_static, 2))], axis=1),
        yaw=np.unwrap(np.concatenate([yaw, np.broadcast_to(static_yaw, (steps, n_static))], axis=1), axis=0),
        velocity=np.concatenate([vel, np.zeros((steps, n_static, 2))], axis=1),
        present=present,
        kind=kinds,
        extent=extent,
        parked=np.concatenate([np.zeros(moving, bool), np.ones(len(parked.length), bool),
                               np.zeros(len(unknown.length), bool)]),
        confidence=confidence,
    )
    hosts = tuple(HostDrive(i, 0.0, tracks.duration) for i in range(config.hosts))
    return SimulatedCity(
        seed=config.seed,
        road_map=road_map,
        signal_ids=SIGNAL_IDS,
        signal_states=signal_states,
        pedestrian_walk=walk,
        tracks=tracks,
        hosts=hosts,
        meta={"dt": DT, "warmup_s": config.warmup_s, "vehicles": config.vehicles},
    )

"""The closed-loop run of one rank: the policy of a name, the scenes and the simulator of an evaluation config,
and every seed driven over the rank's scenes and scored (``python evaluate.py``; ``pipelines.tools.plan_trace``
drives the same scenes with the same pieces)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from lightning import Fabric
from omegaconf import DictConfig
from tqdm import tqdm

from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.idm_agents import IDMAgentsConfig
from pipelines.closed_loop.idm_planner import IDMPlannerPolicy
from pipelines.closed_loop.nuplan_score import NuplanScorer, require_polygons
from pipelines.closed_loop.pdm_closed import PDMClosedPolicy
from pipelines.closed_loop.policies import ConstantVelocityPolicy, LogReplayPolicy
from pipelines.closed_loop.policy import Policy
from pipelines.closed_loop.reactive import IDMConfig
from pipelines.closed_loop.report import rollout_table
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.scoring import DrivableMap, RolloutScorer
from pipelines.closed_loop.simulator import SimulationConfig, Simulator
from pipelines.closed_loop.tracker import BicycleConfig, LQRConfig
from pipelines.registry import MODELS

REFERENCES = ("constant_velocity", "log_replay")  # driven on the same scenes and seeds beside every model
PLANNERS = ("idm", "pdm_closed")  # rule-based planners evaluated like a model, without a checkpoint (closed loop only)
# A trained model (its checkpoint says which: physvarmix, bc_perturb, ...), a reference policy or a planner.
POLICIES = (*MODELS, *REFERENCES, *PLANNERS)


def make_policy(name: str, model, fabric: Fabric, step_s: float, frame_s: float, maps: dict | None = None,
                simulation: SimulationConfig | None = None) -> Policy:
    """The closed-loop policy of that name (a trained model's drives ``model`` under the fabric's autocast; the
    planners follow the lanes of ``maps``, the shards' maps, with the ego footprint of ``simulation``, the
    simulator's config, whose LQR tracker and bicycle PDM-Closed also simulates its proposals with)."""
    if name == "log_replay":
        return LogReplayPolicy(frame_s)
    if name == "constant_velocity":
        return ConstantVelocityPolicy(step_s)
    if name == "idm":
        return IDMPlannerPolicy(maps, simulation.footprint)
    if name == "pdm_closed":
        return PDMClosedPolicy(maps, simulation.footprint, lqr=simulation.lqr, bicycle=simulation.bicycle)
    return MODELS[name].policy(model, step_s, fabric.device, fabric.autocast)


def simulation_scenes(cfg: DictConfig, fc, frame_s: float, split_dir: Path, logs: list[str] | None) -> list:
    """The scenes the closed loop drives: ``num_scenes`` of the split (of ``logs``), with the simulation config's
    history and horizon."""
    sim_cfg = cfg.simulation
    history = round(sim_cfg.history_s / frame_s)
    horizon = None if sim_cfg.horizon_s is None else round(sim_cfg.horizon_s / frame_s)
    return load_scenes(split_dir, fc.lane_points, fc.crosswalk_points, history, horizon, cfg.num_scenes, logs)


def make_simulator(sim_cfg: DictConfig, fc, frame_s: float,
                   maps: dict | None = None) -> tuple[Simulator, EgoFootprint]:
    """The log-replay simulator of a simulation config, and the ego footprint it uses; ``maps``, the shards' maps,
    are what lane-graph agents (``reactive_model: lane_graph``) drive on."""
    footprint = EgoFootprint(**sim_cfg.footprint)
    simulation = SimulationConfig(frame_s, sim_cfg.replan_every, sim_cfg.reactive_agents, IDMConfig(**sim_cfg.idm),
                                  footprint, sim_cfg.ego_controller, LQRConfig(**sim_cfg.lqr),
                                  BicycleConfig(**sim_cfg.bicycle), sim_cfg.reactive_model,
                                  IDMAgentsConfig(**sim_cfg.idm_agents))
    return Simulator(fc, simulation, maps), footprint


def nuplan_scorer(maps: dict, footprint: EgoFootprint, scenes: list, drivable: dict[str, DrivableMap] | None,
                  read_drivable: Callable[[str], DrivableMap]) -> NuplanScorer:
    """nuPlan's closed-loop score (``simulation.nuplan_score``) on the maps of this rank's scenes: the shards'
    lanes (``maps``) with the release's drivable area (``read_drivable`` of a map id, when the off-road definition
    did not read it)."""
    map_ids = sorted({s.map_id for s in scenes})
    require_polygons(maps, map_ids)  # Lyft: a one-line error before the release's drivable area is looked for
    drivable = drivable or {m: read_drivable(m) for m in map_ids}
    return NuplanScorer.from_maps(maps, {m: d.geometry for m, d in drivable.items()}, footprint, map_ids)


def simulated_seeds(cfg: DictConfig, policy: Policy) -> list[int]:
    """The evaluation seeds a policy is simulated with: all of ``seeds``, or the first for a deterministic one."""
    seeds = [int(s) for s in cfg.seeds]
    return seeds[:1] if policy.deterministic else seeds


@dataclass
class RankRun:
    """What one rank's simulation produced: reduced metrics per seed, per-scene rows, rollout tables, the first
    batch with its rollout (plans kept, for the figures), and timing."""

    per_seed: list[dict[str, float]] = field(default_factory=list)
    rows: list[dict] = field(default_factory=list)
    tables: list = field(default_factory=list)
    kept: tuple | None = None
    policy_s: float = 0.0
    wall_s: float = 0.0
    scene_steps: int = 0


def simulate(cfg: DictConfig, simulator: Simulator, policy: Policy, scenes: list, scorer_args: tuple,
             device: torch.device, keep_first: bool, nuplan: NuplanScorer | None = None) -> RankRun:
    """Every seed over this rank's scenes, in batches of ``batch_scenes``; the first seed only for a deterministic
    policy (``simulated_seeds``), whose other seeds would repeat its rollouts. ``nuplan``: nuPlan's score per
    scene too."""
    seeds = simulated_seeds(cfg, policy)
    batches = [scenes[i: i + cfg.batch_scenes] for i in range(0, len(scenes), cfg.batch_scenes)]
    total = len(seeds) * sum(max(s.end for s in b) - 1 for b in batches)
    bar = tqdm(total=total, desc=f"closed loop ({cfg.dataset.name})", unit="step", disable=not keep_first)
    run = RankRun()
    for seed in seeds:
        scorer = RolloutScorer(*scorer_args, **cfg.simulation.metrics, nuplan=nuplan).to(device)
        for i, batch in enumerate(batches):
            keep = keep_first and run.kept is None and i == 0
            rollout = simulator.run(batch, policy, seed, keep_plans=keep, on_step=bar.update)
            values = scorer.update(rollout, batch)
            run.rows += [{"scene_id": sid, "seed": seed, **{k: float(v[b]) for k, v in values.items()}}
                         for b, sid in enumerate(rollout.scene_ids)]
            run.tables.append(rollout_table(rollout))
            run.policy_s += rollout.policy_s
            run.wall_s += rollout.total_s
            run.scene_steps += int(rollout.mask.sum())
            run.kept = (batch, rollout) if keep else run.kept
        run.per_seed.append(scorer.compute())  # a collective: every rank calls it once per seed
    bar.close()
    return run

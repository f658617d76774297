"""Closed-loop evaluation (``python evaluate.py``): the scenes split over the DDP ranks, each rank's run of the
policy and of the reference policies (``pipelines.closed_loop.runner``), every rank's rows gathered on rank 0,
which writes report.json, report.md, per_scene.csv and the figures (each rank its own part of rollouts/) and logs
to wandb."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import torch
import wandb
from lightning import Fabric
from omegaconf import DictConfig, OmegaConf

from core.errors import InputError
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.nuplan_score import fallback_warnings, merge_fallbacks
from pipelines.closed_loop.report import summarise, write_report, write_rollouts
from pipelines.closed_loop.runner import (
    PLANNERS,
    REFERENCES,
    make_policy,
    make_simulator,
    nuplan_scorer,
    simulate,
    simulated_seeds,
    simulation_scenes,
)
from pipelines.closed_loop.scoring import DrivableMap
from pipelines.preprocess.shard_reader import load_maps
from pipelines.visualise.bev import animate_rollout, plot_rollout_overview


def evaluate_closed_loop(cfg: DictConfig, fabric: Fabric, model, fc, features: dict, split_dir: Path,
                         meta: dict, read_drivable: Callable[[str], DrivableMap]) -> None:
    """The policy and the references driven on this rank's share of the scenes; rank 0 writes the run folder.
    ``read_drivable``: a map id's drivable area, from the dataset (nuPlan's off-road and score need it)."""
    run_dir = Path(cfg.paths.run_dir)
    rank, world = fabric.global_rank, fabric.world_size
    frame_s, step_s = 1.0 / features["frame_rate_hz"], features["future_step_s"]
    sim_cfg = cfg.simulation
    scenes = simulation_scenes(cfg, fc, frame_s, split_dir, meta["logs"])
    if len(scenes) < world:
        raise InputError(f"{split_dir}: {len(scenes)} scenes cannot be split over {world} processes")
    mine = scenes[rank::world]
    drivable = None
    if sim_cfg.offroad == "drivable":
        drivable = {m: read_drivable(m) for m in {s.map_id for s in mine}}
    lane_graph = sim_cfg.reactive_agents and sim_cfg.reactive_model == "lane_graph"
    # the shards' maps, read once for whatever needs them: the planners, lane-graph agents, nuPlan's score
    maps = load_maps(split_dir.parent, fc.lane_points, fc.crosswalk_points) \
        if meta["policy"] in PLANNERS or lane_graph or sim_cfg.get("nuplan_score") else None
    simulator, footprint = make_simulator(sim_cfg, fc, frame_s, maps)
    scorer_args = (footprint, frame_s, sim_cfg.offroad, drivable)
    nuplan = nuplan_scorer(maps, footprint, mine, drivable, read_drivable) if sim_cfg.get("nuplan_score") else None
    policy = make_policy(meta["policy"], model, fabric, step_s, frame_s, maps, simulator.cfg)
    meta = {**meta, "deterministic": policy.deterministic, "simulated_seeds": simulated_seeds(cfg, policy)}
    run = simulate(cfg, simulator, policy, mine, scorer_args, fabric.device, keep_first=rank == 0, nuplan=nuplan)
    reference_runs = {name: simulate(cfg, simulator, make_policy(name, None, fabric, step_s, frame_s), mine,
                                     scorer_args, fabric.device, keep_first=False, nuplan=nuplan)
                      for name in REFERENCES if name != meta["policy"]}
    references = {name: summarise(r.per_seed) for name, r in reference_runs.items()}
    reference_rows = [{"policy": name, **row} for name, r in reference_runs.items() for row in r.rows]
    if world > 1:  # every rank scored its own scenes; rank 0 writes them all
        reference_parts = [None] * world
        torch.distributed.all_gather_object(reference_parts, reference_rows)
        reference_rows = [row for part in reference_parts for row in part]
    write_rollouts(run.tables, run_dir / "rollouts" / f"part-{rank:03d}.parquet")
    gathered = [run.rows]
    fallbacks = [{} if nuplan is None else nuplan.fallbacks]
    if world > 1:
        gathered = [None] * world
        torch.distributed.all_gather_object(gathered, run.rows)
        fallbacks = [None] * world
        torch.distributed.all_gather_object(fallbacks, {} if nuplan is None else nuplan.fallbacks)
    if rank == 0:
        # every rank's nuPlan-score fallbacks, one line each in report.json's and report.md's warnings
        meta["warnings"] = [*meta["warnings"], *fallback_warnings(merge_fallbacks(fallbacks), len(scenes))]
        meta = {**meta, "num_scenes": len(scenes), "offroad": sim_cfg.offroad,
                "reactive_agents": sim_cfg.reactive_agents, "reactive_model": sim_cfg.reactive_model,
                "ego_controller": sim_cfg.ego_controller,
                "scene_steps_per_s": run.scene_steps / max(run.wall_s, 1e-9),
                "simulator_share": 1.0 - run.policy_s / max(run.wall_s, 1e-9), "per_seed": run.per_seed}
        per_scene = pd.DataFrame([r for part in gathered for r in part]).sort_values(["seed", "scene_id"])
        figures = _render(run_dir, cfg, run.kept, footprint)
        summary = summarise(run.per_seed)
        reference_per_scene = pd.DataFrame(reference_rows).sort_values(["policy", "seed", "scene_id"])
        write_report(run_dir, summary, meta, per_scene, figures, references, reference_per_scene)
        if cfg.wandb.enabled:
            _log_wandb(cfg, run_dir, summary, figures)


def _render(run_dir: Path, cfg: DictConfig, kept, footprint: EgoFootprint) -> list[str]:
    """The overview figure and the GIFs of the first batch's first scenes (paths relative to run_dir)."""
    if kept is None:
        return []
    batch, rollout = kept
    figures = []
    rows = list(range(min(cfg.render.figures, len(batch))))
    if rows:
        plot_rollout_overview(run_dir / "figures" / "overview.png", batch, rollout, rows, footprint)
        figures.append("figures/overview.png")
    for row in range(min(cfg.render.animations, len(batch))):
        name = f"figures/rollout_{row}_{batch[row].scene_id.replace('/', '_')}.gif"
        animate_rollout(run_dir / name, batch[row], rollout, row, footprint)
        figures.append(name)
    return figures


def _log_wandb(cfg: DictConfig, run_dir: Path, summary: dict[str, float], figures: list[str]) -> None:
    run = wandb.init(project=cfg.wandb.project, entity=cfg.wandb.entity, mode=cfg.wandb.mode, dir=str(run_dir),
                     job_type="evaluate", config=OmegaConf.to_container(cfg, resolve=True),
                     settings=wandb.Settings(silent=True))  # its two dozen console lines become ours, one
    print(f"wandb: {cfg.wandb.mode} run {run.id} in {run_dir / 'wandb'}", file=sys.stderr)
    run.log({f"closed_loop/{k}": v for k, v in summary.items()})
    run.log({f"figures/{Path(f).stem}": wandb.Image(str(run_dir / f)) if f.endswith(".png")
             else wandb.Video(str(run_dir / f)) for f in figures})
    run.finish()

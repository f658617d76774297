"""``python evaluate.py ckpt=PATH``: closed-loop evaluation of a checkpoint on the logged scenes of a dataset
(Hydra; see conf/evaluate.yaml); ``mode=open_loop`` scores the validation windows instead.

Closed loop: loads the scenes from the shards, drives them with the policy in the log-replay simulator for every
seed, scores them with the closed-loop torchmetrics (scenes split over DDP ranks, metrics reduced), drives the
same scenes with the reference policies (constant velocity, log replay), and writes report.json, report.md,
per_scene.csv, rollouts/ (Parquet) and figures into the run folder, whose path is the last line printed.
Open loop: the policy's and constant velocity's ADE / FDE / minADE / minFDE / miss rate over the unperturbed
validation windows, into report.json and report.md.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import torch
import wandb
from lightning import Fabric
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader, default_collate
from tqdm import tqdm

from datamodules.shard_dataset import ShardWindowDataset
from modules.batch import InputSpec
from modules.lightning_module import load_checkpoint
from core.atomic import write_text_atomic
from pipelines.closed_loop.drivable import DrivableArea
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.idm_agents import IDMAgentsConfig
from pipelines.closed_loop.idm_planner import IDMPlannerPolicy
from pipelines.closed_loop.nuplan_score import NuplanScorer, fallback_warnings, merge_fallbacks, require_polygons
from pipelines.closed_loop.pdm_closed import PDMClosedPolicy
from pipelines.closed_loop.policies import MODEL_POLICIES, ConstantVelocityPolicy, LogReplayPolicy
from pipelines.closed_loop.policy import Policy
from pipelines.closed_loop.reactive import IDMConfig
from pipelines.closed_loop.report import rollout_table, summarise, summary_line, write_report, write_rollouts
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.scoring import RolloutScorer
from pipelines.closed_loop.simulator import SimulationConfig, Simulator
from pipelines.closed_loop.tracker import BicycleConfig, LQRConfig
from core.config import hydra_entry
from core.errors import InputError, one_line_errors
from pipelines.features import feature_config
from pipelines.open_loop import constant_velocity_predictor, log_replay_predictor, model_predictor, score_open_loop
from pipelines.preprocess.shard_reader import load_maps
from pipelines.run_config import read_run_config, run_config_beside, run_dataset, run_seed
from core.scene import frames_per_future_step
from pipelines.setting_checks import is_integer
from pipelines.visualise.bev import animate_rollout, plot_rollout_overview

MODES = ("closed_loop", "open_loop")
REFERENCES = ("constant_velocity", "log_replay")  # driven on the same scenes and seeds beside every model
PLANNERS = ("idm", "pdm_closed")  # rule-based planners evaluated like a model, without a checkpoint (closed loop only)
# A trained model (its checkpoint says which: physvarmix, bc_perturb, ...), a reference policy or a planner.
POLICIES = (*MODEL_POLICIES, *REFERENCES, *PLANNERS)


def make_fabric(trainer: DictConfig) -> Fabric:
    """A Fabric on the trainer config's devices and precision (the policy runs under its autocast): DDP (gloo
    on CPU) when there is more than one process."""
    devices, nodes = trainer.get("devices", 1), trainer.get("num_nodes", 1)
    accelerator = trainer.get("accelerator", "cpu")
    world = (devices if isinstance(devices, int) else 1) * nodes
    fabric = Fabric(accelerator=accelerator, devices=devices, num_nodes=nodes, strategy="ddp" if world > 1 else "auto",
                    precision=trainer.get("precision", "32-true"))
    fabric.launch()
    return fabric


@dataclass
class LoadedPolicy:
    """The policy to evaluate: its name (a checkpoint's model or a reference), the model (None for a reference),
    its input spec as a dict, its number of parameters."""

    name: str
    model: torch.nn.Module | None
    inputs: dict
    num_params: int


def load_model(cfg: DictConfig, device: torch.device) -> LoadedPolicy:
    """``cfg.policy``'s: a reference, or the model of ``cfg.ckpt`` (``policy: null``, the default: whichever
    model the checkpoint holds; a model's name: the checkpoint must hold that model)."""
    if cfg.policy is not None and cfg.policy not in POLICIES:
        raise InputError(f"policy must be one of {', '.join(POLICIES)} (or null: the checkpoint's), "
                         f"got {cfg.policy!r}")
    if cfg.policy in (*REFERENCES, *PLANNERS):
        return LoadedPolicy(cfg.policy, None, dataclasses.asdict(InputSpec()), 0)
    if cfg.ckpt is None:
        which = f"policy={cfg.policy}" if cfg.policy else f"a model ({', '.join(MODEL_POLICIES)}: the checkpoint's)"
        raise InputError(f"{which} needs ckpt=PATH (a checkpoint written by train.py), or choose "
                         f"policy={'|'.join((*REFERENCES, *PLANNERS))}")
    module = load_checkpoint(cfg.ckpt, device)
    if cfg.policy is not None and cfg.policy != module.policy:
        raise InputError(f"{cfg.ckpt} holds a {module.policy} model, not policy={cfg.policy} (leave policy out to "
                         "evaluate the checkpoint's model)")
    model = module.model.to(device)
    num_params = sum(p.numel() for p in model.parameters())
    return LoadedPolicy(module.policy, model, dict(module.hparams["inputs"]), num_params)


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
    return MODEL_POLICIES[name](model, step_s, fabric.device, fabric.autocast)


def window_loader(split_dir: Path, fc, features: dict, sample_stride: int, batch_size: int,
                  logs: list[str] | None) -> DataLoader:
    """Every ``sample_stride``-th window of the split in order, unperturbed (each rank of the process group
    takes its own contiguous share, as in training validation)."""
    dataset = ShardWindowDataset(str(split_dir), fc, 0.0, features["lane_points"], features["crosswalk_points"],
                                 shuffle=False, seed=0, sample_stride=sample_stride, logs=logs)
    if len(dataset) == 0:
        raise InputError(f"{split_dir}: no window to evaluate (sample_stride {sample_stride})")
    return DataLoader(dataset, batch_size=batch_size, collate_fn=default_collate)


def training_run(ckpt: str | None) -> dict:
    """The checkpoint's training run (train.py saves its config two levels up): its folder, seed, dataset and
    Table 2 row, so that ``python -m pipelines.tables`` can group evaluation reports by ablation row. The saved
    config is read as data (``pipelines.run_config``): nothing in it is resolved or instantiated."""
    config = run_config_beside(ckpt) if ckpt else None
    if config is None or not config.is_file():
        return {}
    train_cfg = read_run_config(config)
    row = train_cfg.get("ablation_row")
    if row is not None and not isinstance(row, str):
        raise InputError(f"{config}: ablation_row must be a string, got {row!r}")
    return {"train_run": str(config.parent), "train_seed": run_seed(train_cfg, config),
            "train_dataset": run_dataset(train_cfg, config), "ablation_row": row}


def check_arguments(cfg: DictConfig) -> None:
    """The arguments a user types, checked before anything runs (a negative ``num_scenes`` would slice off the
    last scenes, an empty ``seeds`` would score nothing)."""
    if cfg.mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(MODES)}, got {cfg.mode!r}")
    if cfg.mode == "open_loop" and cfg.policy in PLANNERS:
        raise InputError(f"policy={cfg.policy} is a closed-loop planner: use mode=closed_loop")
    if cfg.num_scenes is not None and (not is_integer(cfg.num_scenes) or cfg.num_scenes < 1):
        raise InputError(f"num_scenes must be a positive integer or null (all scenes), got {cfg.num_scenes!r}")
    if not OmegaConf.is_list(cfg.seeds) or len(cfg.seeds) == 0 or not all(is_integer(s) for s in cfg.seeds):
        raise InputError(f"seeds must be a non-empty list of integers, for instance seeds=[0,1,2], got {cfg.seeds!r}")
    for key in ("batch_scenes", "open_loop.sample_stride", "open_loop.batch_size"):
        value = OmegaConf.select(cfg, key)
        if not is_integer(value) or value < 1:
            raise InputError(f"{key} must be a positive integer, got {value!r}")


def dataset_warnings(meta: dict) -> list[str]:
    """A checkpoint scored on another dataset than it was trained on runs (a transfer experiment is legitimate),
    but the report says so."""
    trained_on = meta.get("train_dataset")
    if trained_on is not None and trained_on != meta["dataset"]:
        return [f"the checkpoint was trained on {trained_on} and is evaluated on {meta['dataset']}"]
    return []


def evaluate(cfg: DictConfig) -> Path:
    """Evaluate as configured (``mode``); returns the run folder (``paths.run_dir``)."""
    check_arguments(cfg)
    run_dir = Path(cfg.paths.run_dir)
    fabric = make_fabric(cfg.trainer)
    features = OmegaConf.to_container(cfg.features, resolve=True)
    loaded = load_model(cfg, fabric.device)
    fc = feature_config(features, loaded.inputs, frames_per_future_step(features))
    split_dir = Path(cfg.paths.shards_dir) / cfg.dataset.name / cfg.split
    logs = None if cfg.logs is None else [str(name) for name in cfg.logs]
    meta = {"mode": cfg.mode, "dataset": cfg.dataset.name, "split": cfg.split, "logs": logs,
            "policy": loaded.name, "ckpt": cfg.ckpt, "seeds": list(cfg.seeds), "num_params": loaded.num_params,
            "world_size": fabric.world_size, "precision": str(fabric.strategy.precision.precision),
            **training_run(cfg.ckpt)}
    meta["warnings"] = dataset_warnings(meta)
    if fabric.global_rank == 0:
        for warning in meta["warnings"]:
            print(f"warning: {warning}", file=sys.stderr)
    if cfg.mode == "open_loop":
        _evaluate_open_loop(cfg, fabric, loaded.model, fc, features, split_dir, meta)
    else:
        _evaluate_closed_loop(cfg, fabric, loaded.model, fc, features, split_dir, meta)
    if fabric.global_rank == 0:
        write_text_atomic(run_dir / "config_resolved.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    fabric.barrier()
    return run_dir


def _evaluate_open_loop(cfg: DictConfig, fabric: Fabric, model, fc, features: dict, split_dir: Path,
                        meta: dict) -> None:
    """The policy and constant velocity on the same unperturbed validation windows."""
    loader = window_loader(split_dir, fc, features, cfg.open_loop.sample_stride, cfg.open_loop.batch_size, meta["logs"])
    step_s = features["future_step_s"]
    policy = meta["policy"]
    predictors = {"constant_velocity": constant_velocity_predictor(step_s)}  # the reference, or the policy itself
    if policy in MODEL_POLICIES:
        predictors[policy] = model_predictor(model, fabric.autocast)
    elif policy == "log_replay":
        predictors["log_replay"] = log_replay_predictor()
    per_seed = score_open_loop(predictors, loader, cfg.seeds, fabric.device, fabric.global_rank == 0)
    if fabric.global_rank == 0:
        meta = {**meta, "num_windows": len(loader.dataset) * fabric.world_size,
                "sample_stride": cfg.open_loop.sample_stride, "per_seed": per_seed[policy]}
        references = {name: summarise(rows) for name, rows in per_seed.items() if name != policy}
        write_report(Path(cfg.paths.run_dir), summarise(per_seed[policy]), meta, None, [], references)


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


def _evaluate_closed_loop(cfg: DictConfig, fabric: Fabric, model, fc, features: dict, split_dir: Path,
                          meta: dict) -> None:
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
        drivable = {m: DrivableArea.from_release(Path(cfg.dataset.maps_root), m) for m in {s.map_id for s in mine}}
    lane_graph = sim_cfg.reactive_agents and sim_cfg.reactive_model == "lane_graph"
    # the shards' maps, read once for whatever needs them: the planners, lane-graph agents, nuPlan's score
    maps = load_maps(split_dir.parent, fc.lane_points, fc.crosswalk_points) \
        if meta["policy"] in PLANNERS or lane_graph or sim_cfg.get("nuplan_score") else None
    simulator, footprint = make_simulator(sim_cfg, fc, frame_s, maps)
    scorer_args = (footprint, frame_s, sim_cfg.offroad, drivable)
    nuplan = nuplan_scorer(cfg, maps, footprint, mine, drivable) if sim_cfg.get("nuplan_score") else None
    policy = make_policy(meta["policy"], model, fabric, step_s, frame_s, maps, simulator.cfg)
    meta = {**meta, "deterministic": policy.deterministic, "simulated_seeds": simulated_seeds(cfg, policy)}
    run = _simulate(cfg, simulator, policy, mine, scorer_args, fabric.device, keep_first=rank == 0, nuplan=nuplan)
    reference_runs = {name: _simulate(cfg, simulator, make_policy(name, None, fabric, step_s, frame_s), mine,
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


def nuplan_scorer(cfg: DictConfig, maps: dict, footprint: EgoFootprint, scenes: list,
                  drivable: dict[str, DrivableArea] | None) -> NuplanScorer:
    """nuPlan's closed-loop score (``simulation.nuplan_score``) on the maps of this rank's scenes: the shards'
    lanes (``maps``) with the release's drivable area (read here when the off-road definition did not read it)."""
    map_ids = sorted({s.map_id for s in scenes})
    require_polygons(maps, map_ids)  # Lyft: a one-line error before the release's drivable area is looked for
    drivable = drivable or {m: DrivableArea.from_release(Path(cfg.dataset.maps_root), m) for m in map_ids}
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


def _simulate(cfg: DictConfig, simulator: Simulator, policy: Policy, scenes: list, scorer_args: tuple,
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


@hydra_entry("evaluate")
def main(cfg: DictConfig) -> None:
    with one_line_errors():
        run_dir = evaluate(cfg)
    report = Path(run_dir) / "report.json"
    if report.is_file():  # rank 0 wrote it
        print(summary_line(json.loads(report.read_text())))
        print(run_dir)


if __name__ == "__main__":
    main()

"""An evaluation as configured (conf/evaluate.yaml; ``python evaluate.py``, ``pipelines.tools``): the arguments
checked, the Fabric, the policy to evaluate (a checkpoint's model, a reference or a planner), the run's metadata,
then the closed loop (``pipelines.closed_loop.evaluation``) or the open loop (``pipelines.open_loop``) by
``mode``, and the resolved config saved into the run folder."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
from lightning import Fabric
from omegaconf import DictConfig, OmegaConf

from core.atomic import write_text_atomic
from core.contract import InputSpec, input_spec
from core.errors import InputError
from core.scene import frames_per_future_step
from pipelines.closed_loop.evaluation import evaluate_closed_loop
from pipelines.closed_loop.runner import PLANNERS, POLICIES, REFERENCES
from pipelines.datasets.nuplan.drivable import DrivableArea
from pipelines.open_loop import evaluate_open_loop
from pipelines.registry import MODELS, load_checkpoint
from pipelines.run_config import training_run
from pipelines.setting_checks import is_integer

MODES = ("closed_loop", "open_loop")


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
    its input spec as a dict, its number of parameters, the optimiser steps its checkpoint was trained (None for a
    reference): the report keeps them, so a table made from copied reports still says how long a model trained."""

    name: str
    model: torch.nn.Module | None
    inputs: dict
    num_params: int
    train_steps: int | None = None


def load_model(cfg: DictConfig, device: torch.device) -> LoadedPolicy:
    """``cfg.policy``'s: a reference, or the model of ``cfg.ckpt`` (``policy: null``, the default: whichever
    model the checkpoint holds; a model's name: the checkpoint must hold that model)."""
    if cfg.policy is not None and cfg.policy not in POLICIES:
        raise InputError(f"policy must be one of {', '.join(POLICIES)} (or null: the checkpoint's), "
                         f"got {cfg.policy!r}")
    overrides = model_overrides(cfg)
    if cfg.policy in (*REFERENCES, *PLANNERS):
        if overrides:
            raise InputError(f"model_overrides change a checkpoint's model; policy={cfg.policy} has none")
        return LoadedPolicy(cfg.policy, None, dataclasses.asdict(InputSpec()), 0)
    if cfg.ckpt is None:
        which = f"policy={cfg.policy}" if cfg.policy else f"a model ({', '.join(MODELS)}: the checkpoint's)"
        raise InputError(f"{which} needs ckpt=PATH (a checkpoint written by train.py), or choose "
                         f"policy={'|'.join((*REFERENCES, *PLANNERS))}")
    module = load_checkpoint(cfg.ckpt, device, overrides)
    if cfg.policy is not None and cfg.policy != module.policy:
        raise InputError(f"{cfg.ckpt} holds a {module.policy} model, not policy={cfg.policy} (leave policy out to "
                         "evaluate the checkpoint's model)")
    model = module.model.to(device)
    num_params = sum(p.numel() for p in model.parameters())
    return LoadedPolicy(module.policy, model, dict(module.hparams["inputs"]), num_params, module.loaded_step)


def model_overrides(cfg: DictConfig) -> dict:
    """``cfg.model_overrides`` as plain values ({} when absent or null)."""
    overrides = OmegaConf.select(cfg, "model_overrides")
    return {} if overrides is None else OmegaConf.to_container(overrides, resolve=True)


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
    fc = input_spec(features, loaded.inputs, frames_per_future_step(features))
    split_dir = Path(cfg.paths.shards_dir) / cfg.dataset.name / cfg.split
    logs = None if cfg.logs is None else [str(name) for name in cfg.logs]
    meta = {"mode": cfg.mode, "dataset": cfg.dataset.name, "split": cfg.split, "logs": logs,
            "policy": loaded.name, "ckpt": cfg.ckpt, "seeds": list(cfg.seeds), "num_params": loaded.num_params,
            "train_steps": loaded.train_steps,
            "world_size": fabric.world_size, "precision": str(fabric.strategy.precision.precision),
            **training_run(cfg.ckpt)}
    if overrides := model_overrides(cfg):  # recorded where set: the report says which settings it ran with
        meta["model_overrides"] = overrides
    meta["warnings"] = dataset_warnings(meta)
    if fabric.global_rank == 0:
        for warning in meta["warnings"]:
            print(f"warning: {warning}", file=sys.stderr)
    if cfg.mode == "open_loop":
        evaluate_open_loop(cfg, fabric, loaded.model, fc, features, split_dir, meta)
    else:
        def read_drivable(map_id: str) -> DrivableArea:  # nuPlan's release only: Lyft's config has no maps_root
            return DrivableArea.from_release(Path(cfg.dataset.maps_root), map_id)

        evaluate_closed_loop(cfg, fabric, loaded.model, fc, features, split_dir, meta, read_drivable)
    if fabric.global_rank == 0:
        write_text_atomic(run_dir / "config_resolved.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    fabric.barrier()
    return run_dir

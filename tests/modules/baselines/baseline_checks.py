"""What every Table 1 baseline's tests check (test_bc_perturb.py, test_ccil.py, test_vector_chauffeur.py beside it):
its tiny model trained a few steps on both samples, the checkpoint naming its policy, closed-loop and open-loop
evaluation through evaluate() dispatched by the checkpoint, the renders, and Table 1's parameter count."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from train_helpers import TINY_BASELINES

from core.config import compose_config
from core.contract import input_spec
from core.scene import frames_per_future_step
from modules.lightning_module import read_checkpoint
from modules.planning_module import PlanningModule
from modules.summary import compose_model_config
from modules.summary import main as summary
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.simulator import Simulator
from pipelines.evaluation import evaluate
from pipelines.registry import load_checkpoint
from pipelines.setting_checks import check_choices
from pipelines.training import train
from pipelines.visualise.__main__ import main as visualise

DATASETS = ("lyft", "nuplan")
SPLITS = {"lyft": "train", "nuplan": "mini"}  # two scenes at least (the small Lyft sample validates on one)
STEPS = 3


def train_tiny(cfg_train, tmp_path_factory, name: str) -> dict[str, Path]:
    """The baseline's tiny model (TINY_BASELINES) trained STEPS steps on each sample: dataset -> last.ckpt."""
    out = {}
    for dataset in DATASETS:
        run_dir = tmp_path_factory.mktemp(f"{name}_{dataset}")
        train(cfg_train(run_dir, f"dataset={dataset}", f"trainer.max_steps={STEPS}",
                        f"trainer.val_check_interval={STEPS}", "logger=csv", model=TINY_BASELINES[name]))
        out[dataset] = run_dir / "checkpoints" / "last.ckpt"
    return out


def check_trained(ckpt: Path, name: str, module_class: type[PlanningModule]) -> PlanningModule:
    """The checkpoint names the policy and loads as its module with finite weights; the validation logged finite
    losses and open-loop metrics and drew its BEV figure. Returns the module."""
    raw = read_checkpoint(ckpt)
    assert raw["policy"] == name and raw["global_step"] == STEPS
    module = load_checkpoint(ckpt)
    assert isinstance(module, module_class)
    assert all(torch.isfinite(p).all() for p in module.parameters())
    metrics = (ckpt.parent.parent / "metrics.csv").read_text().splitlines()
    header, last = metrics[0].split(","), metrics[-1].split(",")
    for key in ("val/loss", "val/ade", "val/min_fde"):
        assert math.isfinite(float(last[header.index(key)])), key
    assert (ckpt.parent.parent / "figures" / f"val_step{STEPS}.png").is_file()  # the validation BEV callback drew it
    return module


def check_evaluates(ckpt: Path, cfg_eval, tmp_path: Path, dataset: str, name: str) -> tuple[dict, dict]:
    """evaluate() on the checkpoint alone (no policy named) closed loop and open loop: the reports name the policy,
    count its parameters and carry the references. Returns (closed, open) report.json."""
    params = sum(p.numel() for p in load_checkpoint(ckpt).model.parameters())
    evaluate(cfg_eval(tmp_path / "closed", dataset, f"ckpt={ckpt}", f"split={SPLITS[dataset]}", "num_scenes=2",
                      "simulation.horizon_s=2.0"))
    closed = json.loads((tmp_path / "closed" / "report.json").read_text())
    assert closed["policy"] == name and closed["num_params"] == params and closed["num_scenes"] == 2
    assert set(closed["references"]) == {"constant_velocity", "log_replay"}
    for key in ("collision_pct", "offroad_pct", "discomfort_pct"):
        assert 0.0 <= closed[key] <= 100.0, key
    assert closed["l2_m"] > 0.0  # not the log
    assert f"| **{name}** |" in (tmp_path / "closed" / "report.md").read_text()
    evaluate(cfg_eval(tmp_path / "open", dataset, f"ckpt={ckpt}", "mode=open_loop", "open_loop.sample_stride=40"))
    opened = json.loads((tmp_path / "open" / "report.json").read_text())
    assert opened["policy"] == name and set(opened["references"]) == {"constant_velocity"}
    assert opened["ade_m"] > 0.0 and opened["min_ade_m"] == pytest.approx(opened["ade_m"])  # one trajectory
    return closed, opened


def simulator_step(ckpt: Path, shards: Path, t: int = 30) -> tuple[PlanningModule, list, dict]:
    """(the checkpoint's module, the Lyft sample's first two scenes, the simulator's inputs of both at frame t)."""
    module = load_checkpoint(ckpt)
    features = compose_config("train", []).features
    fc = input_spec(features, dict(module.hparams["inputs"]), frames_per_future_step(features))
    scenes = load_scenes(shards / "lyft" / "train", 20, 13, 0, None, 2)
    return module, scenes, Simulator(fc).inputs([s.arrays for s in scenes], [t, t])


def check_plan_is_the_trajectory_from_the_ego_pose(plan, local: torch.Tensor, scenes: list, t: int = 30) -> None:
    """The plan's poses are the model's trajectories [B, S, T, 3] (the first of each row) mapped from the ego's own
    frame at t to the world by hand; poses only, on the 0.2 s grid."""
    for b, scene in enumerate(scenes):
        x, y, yaw = *scene.arrays.ego_xy[t], scene.arrays.ego_yaw[t]
        px, py, pyaw = local[b, 0].double().numpy().T
        expected = np.column_stack([x + math.cos(yaw) * px - math.sin(yaw) * py,
                                    y + math.sin(yaw) * px + math.cos(yaw) * py, yaw + pyaw])
        np.testing.assert_allclose(plan.poses[b], expected, atol=1e-4)
    np.testing.assert_allclose(plan.times, 0.2 * np.arange(1, 16))
    assert plan.kinematics is None  # poses only: the simulator differentiates them


def check_renders(ckpt: Path, shards: Path, tmp_path: Path) -> None:
    """pipelines.visualise --ckpt draws the checkpoint's plan."""
    assert visualise(["--shards", str(shards / "lyft" / "train"), "--ckpt", str(ckpt), "--frames", "10,30",
                      "--out", str(tmp_path), "--quiet"]) == 0
    assert len(list(tmp_path.glob("*.png"))) == 1


def check_paper_size(experiment: str, table_1: float, capsys) -> int:
    """The experiment's model at paper size has Table 1's parameter count within 15 %, and modules.summary's last
    line says the same count. Returns it."""
    model = instantiate(compose_model_config([f"experiment={experiment}"]), _convert_="all").model
    count = sum(p.numel() for p in model.parameters())
    assert abs(count - table_1) <= 0.15 * table_1, count
    summary([f"experiment={experiment}"])
    assert capsys.readouterr().out.strip().splitlines()[-1] == f"total_params={count}"
    return count


def sample_cpu_config(name: str, tmp_path: Path, width: int = 64) -> tuple[DictConfig, Any]:
    """``experiment=baseline/<name> size=sample_cpu``: the choices exist, the CPU widths (the shared ones unless the
    baseline's size file narrows them to ``width``) and the baseline's head width apply, the model is the
    baseline's. Returns (the train config, its datamodule)."""
    check_choices({"experiment": f"baseline/{name}", "size": "sample_cpu"})
    cfg = compose_config("train", [f"experiment=baseline/{name}", "size=sample_cpu", f"paths.shards_dir={tmp_path}"])
    assert cfg.model.transformer.d_model == width and cfg.model.encoder.global_layers == 1
    assert cfg.model.head.hidden_dim == width and cfg.trainer.max_steps == 1000
    assert instantiate(cfg.model, _convert_="all").policy == name
    return cfg, instantiate(cfg.datamodule, _convert_="all")

"""``python -m pipelines.tools.plan_trace ckpt=PATH dataset=lyft|nuplan [num_scenes=10] [--every 1.0]``: a
checkpoint's closed loop plan by plan (docs/learning.md's diagnosis). Drives the scenes as ``evaluate.py`` does
(the same config and overrides, seed ``seeds[0]``) and prints, every ``every_s`` seconds of each scene, the ego's
deviation from the logged path, its heading error and speed against the log (as ``pipelines.tools.drift``), and
how far from the logged path the executed plan and the top mode's mean put the ego 1 s and 3 s later: whether
each plan pulls a deviation back or carries it on. Prints a CSV."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig, OmegaConf

from core.config import compose_config
from core.contract import input_spec
from core.errors import InputError, one_line_errors
from core.scene import frames_per_future_step
from pipelines.closed_loop.report import rollout_table
from pipelines.closed_loop.runner import make_policy, make_simulator, simulation_scenes
from pipelines.evaluation import check_arguments, load_model, make_fabric
from pipelines.tools.drift import path_deviation, scene_trace

AHEAD_S = (1.0, 3.0)


def plan_trace(cfg: DictConfig, every_s: float = 1.0) -> pd.DataFrame:
    """One row per scene and traced plan (see the module docstring)."""
    check_arguments(cfg)
    fabric = make_fabric(cfg.trainer)
    features = OmegaConf.to_container(cfg.features, resolve=True)
    loaded = load_model(cfg, fabric.device)
    fc = input_spec(features, loaded.inputs, frames_per_future_step(features))
    frame_s, step_s = 1.0 / features["frame_rate_hz"], features["future_step_s"]
    logs = None if cfg.logs is None else [str(name) for name in cfg.logs]
    scenes = simulation_scenes(cfg, fc, frame_s, Path(cfg.paths.shards_dir) / cfg.dataset.name / cfg.split, logs)
    simulator, _ = make_simulator(cfg.simulation, fc, frame_s)
    policy = make_policy(loaded.name, loaded.model, fabric, step_s, frame_s)
    every = max(1, round(every_s / frame_s))
    rows = []
    for start in range(0, len(scenes), cfg.batch_scenes):
        batch = scenes[start: start + cfg.batch_scenes]
        rollout = simulator.run(batch, policy, int(cfg.seeds[0]), keep_plans=True)
        table = rollout_table(rollout).to_pandas()
        for b, scene in enumerate(batch):
            trace = scene_trace(table[table["scene_id"] == scene.scene_id]).set_index("step")
            log_xy, log_valid = rollout.log_pose[b, :, :2], rollout.log_valid[b]
            for t, plan in sorted(rollout.plans.items()):
                if t % every or t not in trace.index or t >= scene.end - 1:
                    continue
                row = {"scene_id": scene.scene_id, **trace.loc[t].to_dict()}
                ahead = [int(np.abs(plan.times - s).argmin()) for s in AHEAD_S]
                candidates = {"plan": plan.poses[b, :, :2]}
                if "modes" in plan.extras:
                    candidates["mode"] = plan.extras["modes"][b, plan.extras["mode_probs"][b].argmax(), :, :2]
                for name, points in candidates.items():
                    for s, i in zip(AHEAD_S, ahead, strict=True):
                        deviation = path_deviation(points[i: i + 1], log_xy, log_valid)[0]
                        row[f"{name}_{s:g}s_deviation_m"] = float(deviation)
                rows.append(row)
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.plan_trace", description=__doc__)
    parser.add_argument("overrides", nargs="+", help="evaluate.py's overrides: ckpt=PATH, dataset=..., num_scenes=...")
    parser.add_argument("--every", type=float, default=1.0, help="seconds between traced plans (default 1)")
    args = parser.parse_args()
    with one_line_errors():
        cfg = compose_config("evaluate", args.overrides)
        if cfg.ckpt is None:
            raise InputError("plan_trace needs ckpt=PATH (a checkpoint written by train.py)")
        trace = plan_trace(cfg, args.every)
    print(trace.to_csv(index=False, float_format="%.2f"), end="")


if __name__ == "__main__":
    main()

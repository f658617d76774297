"""Closed-loop evaluation end to end: the oracle scores zero, a straight-driving policy is flagged, batched and
one-scene-at-a-time simulation agree, DDP gives the single-process report, bad input gets one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch

from core.contract import InputSpec
from core.errors import InputError
from core.geometry import to_world
from modules.batch import SCENE_KEYS
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.policies import CausalWindowPolicy, ConstantVelocityPolicy
from pipelines.closed_loop.policy import Plan
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.scoring import RolloutScorer
from pipelines.closed_loop.simulator import Simulator
from pipelines.evaluation import evaluate
from pipelines.features import build_sample
from pipelines.registry import MODELS, load_checkpoint

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def run_eval(cfg_eval, run_dir: Path, dataset: str, *overrides: str) -> dict:
    """evaluate() with the composed config on the small sample; returns report.json."""
    evaluate(cfg_eval(run_dir, dataset, *overrides))
    return json.loads((run_dir / "report.json").read_text())


@pytest.mark.parametrize("dataset, split", [("lyft", "train"), ("nuplan", "mini")])
def test_the_log_replaying_oracle_scores_zero(cfg_eval, tmp_path, dataset, split):
    report = run_eval(cfg_eval, tmp_path, dataset, "policy=log_replay", f"split={split}", "num_scenes=2")
    assert report["num_scenes"] == 2
    for key in ("collision_pct", "offroad_pct", "offroad_lateral_pct", "offroad_l5kit_pct"):
        assert report[key] == 0.0, key
    assert report["l2_m"] < 1e-9
    if dataset == "nuplan":
        assert report["offroad_drivable_pct"] == 0.0
    rollouts = pq.read_table(tmp_path / "rollouts").to_pandas()
    assert {"scene_id", "seed", "step", "time_s", "sim_x", "sim_y", "sim_yaw", "log_x", "log_y",
            "log_yaw"} <= set(rollouts.columns)
    assert np.abs(rollouts[["sim_x", "sim_y"]].to_numpy() - rollouts[["log_x", "log_y"]].to_numpy()).max() < 1e-9
    assert len(pd.read_csv(tmp_path / "per_scene.csv")) == 2


def test_reactive_agents_keep_clear_of_the_replayed_ego(cfg_eval, tmp_path):
    report = run_eval(cfg_eval, tmp_path, "nuplan", "policy=log_replay", "num_scenes=3",
                      "simulation.reactive_agents=true")
    assert report["reactive_agents"] is True and report["collision_pct"] == 0.0 and report["l2_m"] < 1e-9


def test_a_policy_driving_straight_is_flagged_where_the_road_curves(shards):
    scenes = load_scenes(shards / "lyft" / "train", 20, 13, 0, None)
    rollout = Simulator(InputSpec()).run(scenes, ConstantVelocityPolicy(0.2), seed=0)
    scorer = RolloutScorer(EgoFootprint(4.87, 1.85), 0.1, "lateral")
    flagged = scorer.update(rollout)["offroad_lateral"]
    turning = [np.ptp(np.unwrap(s.arrays.ego_yaw)) > 0.5 for s in scenes]
    assert any(turning)
    for turns, off in zip(turning, flagged, strict=True):
        if turns:
            assert off == 1.0
    # Off the path means off the road's lane: the straight line leaves the logged path by metres.
    assert np.abs(rollout.sim_pose[..., :2] - rollout.log_pose[..., :2])[rollout.mask].max() > 5.0


def test_step_inputs_are_the_training_features_of_the_newest_frame(shards):
    scene = load_scenes(shards / "nuplan" / "mini", 20, 13, 0, None, 1)[0].arrays
    cfg = InputSpec()
    simulator = Simulator(cfg)
    for t in (0, 37, scene.num_frames - 5):
        step = simulator.inputs([scene], [t])
        window = build_sample(scene, t, cfg, 0.0, np.random.default_rng(0))
        for key in SCENE_KEYS:
            np.testing.assert_array_equal(step[key][0, 0], window[key][-1], err_msg=key)
        np.testing.assert_allclose(step["ego_state0"][0], window["ego_state0"], atol=1e-6)


def deterministic_policy(checkpoint: Path) -> CausalWindowPolicy:
    model = load_checkpoint(checkpoint).model
    model.sampler = replace(model.sampler, enabled=False)  # mode means: no sampling noise to share out
    return CausalWindowPolicy(model, 0.2)


def test_batched_and_one_scene_at_a_time_simulation_agree(shards, checkpoint):
    scenes = [replace(s, end=s.start + 12) for s in load_scenes(shards / "nuplan" / "mini", 20, 13, 20, None, 3)]
    simulator = Simulator(InputSpec())
    policy = deterministic_policy(checkpoint)
    batched = simulator.run(scenes, policy, seed=0)
    for b, scene in enumerate(scenes):
        single = simulator.run([scene], policy, seed=0)
        np.testing.assert_allclose(batched.sim_pose[b, : scene.end], single.sim_pose[0], atol=1e-4)
    assert np.abs(batched.sim_pose - batched.log_pose)[batched.simulated].max() > 1e-3  # the model drove


@pytest.mark.parametrize("mean_first", [True, False])
def test_a_policy_declared_deterministic_repeats_its_rollout(shards, checkpoint, mean_first):
    """evaluate.py simulates a deterministic policy once: with nms.mean_first the rollouts of two seeds are
    identical; drawing the executed plan (the paper's setting) they differ, and the policy says it samples."""
    scenes = [replace(s, end=20) for s in load_scenes(shards / "lyft" / "train", 20, 13, 10, None, 2)]
    model = load_checkpoint(checkpoint).model
    model.sampler = replace(model.sampler, mean_first=mean_first)
    policy = CausalWindowPolicy(model, 0.2)
    assert policy.deterministic == mean_first
    simulator = Simulator(InputSpec())
    first, second = (simulator.run(scenes, policy, seed=seed).sim_pose for seed in (0, 1))
    assert np.array_equal(first, second) == mean_first


def test_the_model_drives_through_its_mpc_accelerations(shards, checkpoint):
    """Closed-loop motion must depend on the model: with the paper's dynamics the MPC's controls reach the
    position only steps later (through the accelerations), so executing plan poses alone would make every
    model drive at constant velocity. Two models with different head weights must drive differently."""
    scenes = [replace(s, end=25) for s in load_scenes(shards / "lyft" / "train", 20, 13, 0, None, 2)]
    simulator = Simulator(InputSpec())
    model = load_checkpoint(checkpoint).model
    first = simulator.run(scenes, CausalWindowPolicy(model, 0.2), seed=0)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.head.parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=generator))
    second = simulator.run(scenes, CausalWindowPolicy(model, 0.2), seed=0)
    assert np.abs(first.sim_pose - second.sim_pose)[first.simulated].max() > 0.05


def test_an_mpc_plans_kinematics_become_the_egos_state(shards):
    """A plan whose kinematics say 2 m/s^2 along the heading: the ego state the policy sees next (ego_state0, in
    the body frame) carries that acceleration, reached by interpolation within a few frames."""
    scenes = [replace(s, end=21) for s in load_scenes(shards / "lyft" / "train", 20, 13, 0, None, 1)]
    seen = []
    times = 0.2 * np.arange(1, 16)

    class Accelerating:
        deterministic, scene_inputs = True, False  # reads the ego state only

        def reset(self, scenes, seed):
            pass

        def plan(self, inputs, t):
            x0 = inputs["ego_state0"].astype(np.float64)  # x, y, psi, v_x, v_y, psi_dot, a_x, a_y, psi_ddot
            seen.append(x0[0])
            along = x0[:, 3:4] * times  # poses at the current speed, as the paper's Euler MPC's first steps
            local = np.stack([x0[:, 0:1] + along * np.cos(x0[:, 2:3]), x0[:, 1:2] + along * np.sin(x0[:, 2:3]),
                              np.repeat(x0[:, 2:3], len(times), 1)], -1)
            poses = to_world(local, inputs["origin"], inputs["heading"])
            c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
            v = x0[:, 3:4] + 2.0 * times
            kinematics = np.stack([v * c, v * s, 2 * c, 2 * s, 0 * v, 0 * v], -1)
            return Plan(times, poses, {}, kinematics)

    Simulator(InputSpec()).run(scenes, Accelerating(), seed=0)
    accel = np.array([x[6] for x in seen])
    assert accel[12:] == pytest.approx(2.0, abs=1e-3)  # halfway to the plan's value every 0.1 s frame
    assert seen[-1][3] > seen[0][3] + 2.0  # and the speed follows


def test_evaluate_a_checkpoint_writes_the_report_rollouts_and_figures(cfg_eval, checkpoint, tmp_path):
    report = run_eval(cfg_eval, tmp_path, "lyft", f"ckpt={checkpoint}", "seeds=[0,1]", "simulation.horizon_s=2.0",
                      "render.figures=1", "render.animations=1", "wandb.enabled=true")
    module = load_checkpoint(checkpoint)
    assert report["num_params"] == sum(p.numel() for p in module.parameters())
    for key in ("collision_pct", "offroad_pct", "discomfort_pct", "l2_m"):
        assert 0.0 <= report[key] and report[f"{key}_std"] >= 0.0
    assert report["l2_m"] > 0.0 and report["seeds"] == [0, 1]
    # nms.mean_first (the default): the executed plan is the top mode's mean, so seed 1 would repeat seed 0
    assert report["deterministic"] and report["simulated_seeds"] == [0] and len(report["per_seed"]) == 1
    assert report["train_run"] == str(checkpoint.parent.parent) and report["train_seed"] == 0
    assert report["train_steps"] == 2  # the fixture's trainer.max_steps, from the checkpoint itself
    md = (tmp_path / "report.md").read_text()
    assert "| Method | #Params | Collision % | Off-road % | Discomfort % | L2 m |" in md
    assert (tmp_path / "figures" / "overview.png").stat().st_size > 0
    assert len(list((tmp_path / "figures").glob("*.gif"))) == 1
    assert len(pd.read_csv(tmp_path / "per_scene.csv")) == 1  # one scene x the one simulated seed
    assert "seed 0 only: the policy is deterministic" in md
    per_scene = pd.read_csv(tmp_path / "per_scene.csv")
    # scene-level counts and intervals: the two seeds' rows pooled, or seed 0's alone where seed 1 repeats them
    pooled = per_scene[per_scene.seed.isin(report["scene_interval_seeds"])]
    assert report["scene_interval_seeds"] in ([0], [0, 1])
    assert report["collision_pct_failed"] == pooled.collision.sum() and report["collision_pct_scenes"] == len(pooled)
    assert report["offroad_l5kit_pct_scenes"] == len(pooled)
    lo, hi = report["collision_pct_ci"]
    assert 0.0 <= lo <= report["collision_pct"] <= hi <= 100.0
    assert report["l2_m_scene_mean"] == pytest.approx(pooled.l2.mean(), abs=1e-4)
    assert report["l2_m_ci"][0] <= report["l2_m_scene_mean"] <= report["l2_m_ci"][1]
    assert "± is the standard deviation over evaluation seeds" in md
    references = pd.read_csv(tmp_path / "per_scene_references.csv")
    assert list(references.columns) == ["policy", *per_scene.columns]
    assert references.groupby("policy").scene_id.nunique().to_dict() == {"constant_velocity": 1, "log_replay": 1}
    oracle = report["references"]["log_replay"]  # the same rollout for every seed: its scene counted once
    assert oracle["scene_interval_seeds"] == [0] and oracle["collision_pct_scenes"] == 1
    assert oracle["collision_pct_failed"] == 0 and oracle["l2_m_ci"] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert "| log_replay (reference) | – | 0.00 ± 0.00 (0/1, 95 % CI 0.0-79.3) |" in md
    assert list((tmp_path / "wandb").glob("offline-run-*"))
    assert (tmp_path / "config_resolved.yaml").is_file()


def test_the_same_seed_drives_the_same_and_another_seed_samples_differently(shards, checkpoint):
    scenes = [replace(s, end=12) for s in load_scenes(shards / "lyft" / "train", 20, 13, 0, None, 2)]
    policy = CausalWindowPolicy(load_checkpoint(checkpoint).model, 0.2)
    simulator = Simulator(InputSpec())
    first, again, other = (simulator.run(scenes, policy, seed, keep_plans=True) for seed in (0, 0, 1))
    np.testing.assert_array_equal(first.sim_pose, again.sim_pose)
    for t, plan in first.plans.items():
        np.testing.assert_array_equal(plan.extras["samples"], again.plans[t].extras["samples"])
    assert not np.array_equal(first.plans[0].extras["samples"], other.plans[0].extras["samples"])  # NMS noise


@pytest.mark.timeout(600)
def test_ddp_over_two_processes_gives_the_single_process_report(shards, tmp_path):
    maps = shards.parent / "sample" / "nuplan" / "maps"
    common = ["policy=constant_velocity", "dataset=nuplan", f"dataset.maps_root={maps}", "logs=null", "num_scenes=3",
              "simulation.horizon_s=4.0", f"paths.shards_dir={shards}", "wandb.enabled=false", "render.figures=0",
              "render.animations=0"]
    reports = {}
    for trainer in ("cpu", "ddp_cpu"):
        out = tmp_path / trainer
        proc = subprocess.run([sys.executable, "evaluate.py", *common, f"trainer={trainer}", f"hydra.run.dir={out}"],
                              cwd=ROOT, capture_output=True, text=True, timeout=540)
        assert proc.returncode == 0, proc.stderr[-3000:]
        reports[trainer] = json.loads((out / "report.json").read_text())
    assert reports["ddp_cpu"]["world_size"] == 2
    assert "cls_nr" in reports["cpu"] and any(key.startswith("nuplan_") for key in reports["cpu"])
    for key, value in reports["cpu"].items():
        if key.endswith("_pct") or key == "l2_m" or key.startswith(("cls_nr", "nuplan_")):  # nuPlan's score too
            assert reports["ddp_cpu"][key] == pytest.approx(value, abs=1e-9, nan_ok=True), key
    assert len(pq.read_table(tmp_path / "ddp_cpu" / "rollouts").to_pandas().scene_id.unique()) == 3


@pytest.mark.parametrize("overrides, message", [
    (["ckpt=/nonexistent/last.ckpt"], "checkpoint not found: /nonexistent/last.ckpt"),
    (["policy=log_replay", "paths.shards_dir=/nonexistent"], "no shards at /nonexistent/lyft/validate"),
    (["policy=magic"], "policy must be one of"),
    ([], f"a model ({', '.join(MODELS)}: the checkpoint's) needs ckpt=PATH"),  # every registered model has a policy
    (["policy=log_replay", "num_scenes=-1"], "num_scenes must be a positive integer or null"),
    (["policy=log_replay", "num_scenes=0"], "num_scenes must be a positive integer or null"),
    (["policy=log_replay", "seeds=[]"], "seeds must be a non-empty list of integers"),
    (["policy=log_replay", "batch_scenes=0"], "batch_scenes must be a positive integer"),
    (["policy=constant_velocity", "+model_overrides.mpc.max_curvature=0.2"],
     "model_overrides change a checkpoint's model; policy=constant_velocity has none"),
])
def test_bad_input_gets_a_one_line_error(overrides, message, tmp_path):
    proc = subprocess.run([sys.executable, "evaluate.py", *overrides, f"hydra.run.dir={tmp_path}"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], proc.stderr


def test_a_corrupt_checkpoint_is_named(tmp_path):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    proc = subprocess.run([sys.executable, "evaluate.py", f"ckpt={bad}", f"hydra.run.dir={tmp_path / 'run'}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stderr.startswith(f"error: {bad}: not a PhysVarMix checkpoint")


def test_model_overrides_change_the_checkpoint_s_settings_and_the_report_records_them(cfg_eval, checkpoint,
                                                                                     tmp_path):
    """The same weights with the MPC's curvature bound for this evaluation; a setting the model lacks is one line."""
    overrides = ("+model_overrides.mpc.max_curvature=0.2", "+model_overrides.mpc.iterations=3")
    evaluate(cfg_eval(tmp_path, "lyft", f"ckpt={checkpoint}", "num_scenes=1", "simulation.horizon_s=1.0", *overrides))
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["model_overrides"] == {"mpc": {"max_curvature": 0.2, "iterations": 3}}
    plain = tmp_path / "plain"
    evaluate(cfg_eval(plain, "lyft", f"ckpt={checkpoint}", "num_scenes=1", "simulation.horizon_s=1.0"))
    assert "model_overrides" not in json.loads((plain / "report.json").read_text())
    with pytest.raises(InputError, match=r"model_overrides mpcc: not a setting of this checkpoint's model \(causal"):
        evaluate(cfg_eval(tmp_path / "bad", "lyft", f"ckpt={checkpoint}", "+model_overrides.mpcc.x=1"))


def test_a_checkpoint_of_another_dataset_is_evaluated_with_a_warning(cfg_eval, checkpoint, tmp_path, capsys):
    """Transfer is a legitimate experiment, so it runs, but the report and stderr say so."""
    evaluate(cfg_eval(tmp_path, "nuplan", f"ckpt={checkpoint}", "num_scenes=1", "simulation.horizon_s=1.0"))
    warning = "the checkpoint was trained on lyft and is evaluated on nuplan"
    assert json.loads((tmp_path / "report.json").read_text())["warnings"] == [warning]
    assert f"**Warning:** {warning}." in (tmp_path / "report.md").read_text()
    assert f"warning: {warning}" in capsys.readouterr().err
    same = tmp_path / "same"
    evaluate(cfg_eval(same, "lyft", f"ckpt={checkpoint}", "num_scenes=1", "simulation.horizon_s=1.0"))
    assert json.loads((same / "report.json").read_text())["warnings"] == []


def test_a_policy_without_scene_inputs_drives_the_same_without_the_features(shards):
    """Constant velocity reads only the ego's state, so the simulator skips the scene features for it: the same
    rollout as with them, and the ego inputs equal build_step's."""
    scenes = [replace(s, end=30) for s in load_scenes(shards / "lyft" / "train", 20, 13, 10, None, 2)]
    simulator = Simulator(InputSpec())

    class WithFeatures(ConstantVelocityPolicy):
        scene_inputs = True

    assert not ConstantVelocityPolicy.scene_inputs
    lean = simulator.run(scenes, ConstantVelocityPolicy(0.2), seed=0)
    full = simulator.run(scenes, WithFeatures(0.2), seed=0)
    assert np.array_equal(lean.sim_pose, full.sim_pose)
    live = [s.arrays for s in scenes]
    ego, every = simulator.inputs(live, [12, 20], scene_inputs=False), simulator.inputs(live, [12, 20])
    assert set(ego) == {"ego_state0", "origin", "heading"} and set(SCENE_KEYS) <= set(every)
    for key in ego:
        np.testing.assert_array_equal(ego[key], every[key])

"""nuPlan's closed-loop score wired into the closed loop (pipelines/closed_loop/nuplan_score.py): hand-built rollouts
on a straight two-lane road whose scores follow from the devkit's rules (docs/nuplan-metrics.md), the documented
fallbacks with one warning per evaluation, the report's keys (cls_nr, the sub-metrics, per_scene.csv's columns) and a
real evaluation on the small sample."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from shapely.geometry import box
from test_closed_loop import ROOT

from core.errors import InputError
from core.scene import Category, MapArrays, SceneArrays
from pipelines.closed_loop import report
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.nuplan_score import (
    COLUMNS,
    SCORE_COLUMN,
    SUB_METRICS,
    NuplanScorer,
    fallback_warnings,
    merge_fallbacks,
    shapely_map,
    track_velocities,
)
from pipelines.closed_loop.scenes import EvalScene
from pipelines.closed_loop.scoring import RolloutScorer
from pipelines.closed_loop.simulator import Rollout
from pipelines.evaluation import evaluate

pytestmark = pytest.mark.usefixtures("one_torch_thread")

PACIFICA = EgoFootprint(5.176, 2.297, 1.461)  # conf/footprint/nuplan.yaml
DT, SPEED = 0.1, 10.0
FRAMES, START = 36, 5  # frames 0 .. 4 are history, 31 frames (3 s) are scored


def road(speed_limit: float = 15.0, offset_y: float = 0.0) -> MapArrays:
    """Two 4 m wide lanes along +x, lane_a from x = -50 to 150 and lane_b on to 400, lane_a -> lane_b, each its
    own roadblock, at y = offset_y."""
    def lane(x0: float, x1: float) -> np.ndarray:
        x = np.linspace(x0, x1, 20)
        return np.stack([np.column_stack([x, np.full(20, y)]) for y in (offset_y, offset_y + 2, offset_y - 2)],
                        axis=1).reshape(20, 6)

    geometry = np.stack([lane(-50, 150), lane(150, 400)])
    return MapArrays(geometry, np.zeros(2, bool), {"lane_a": 0, "lane_b": 1}, np.zeros((0, 13, 2)),
                     lane_links=np.array([[0, 0, 1], [1, 1, 0]], np.int32),
                     lane_speed_limit=np.full(2, speed_limit),
                     lane_polygons=np.array([box(-50, offset_y - 2, 150, offset_y + 2),
                                             box(150, offset_y - 2, 400, offset_y + 2)], object),
                     lane_roadblock=np.array(["1", "2"], object))


def scene_arrays(static: list[tuple[float, float, float, float]] = ()) -> SceneArrays:
    """A scene's arrays, only what the score reads filled: static objects (x, y, length, width) at every frame."""
    frames = np.repeat(np.arange(FRAMES, dtype=np.int32), len(static))
    rows = np.array(static * FRAMES, float).reshape(-1, 4)
    return SceneArrays(
        ego_xy=np.zeros((FRAMES, 2)), ego_yaw=np.zeros(FRAMES), timestamp_s=DT * np.arange(FRAMES), goal=np.zeros(2),
        slot=np.full((FRAMES, 0), -1, np.int32), agent_xy=np.zeros((0, 2)), agent_yaw=np.zeros(0),
        agent_velocity=np.zeros((0, 2)), agent_category=np.zeros(0, np.int8), agent_extent=np.zeros((0, 2)),
        light_onehot=np.zeros((FRAMES, 0, 4), np.float32), lanes=np.zeros((0, 20, 6)),
        crosswalks=np.zeros((0, 13, 2)), ego_kinematics=np.zeros((FRAMES, 7)),
        static_frame=frames, static_track=np.tile(np.arange(len(static)), FRAMES),
        static_xy=rows[:, :2], static_yaw=np.zeros(len(rows), np.float32),
        static_extent=rows[:, 2:].astype(np.float32),
        static_category=np.full(len(rows), Category.TRAFFIC_CONE, np.int8))


def rollout(speed: float = SPEED, agents: np.ndarray | None = None, frames: int = FRAMES,
            start: int = START) -> Rollout:
    """One scene: the ego's rear axle along y = 0 from x = 0 at ``speed``, the log the same (log replay);
    ``agents`` [T, A, 5] vehicle boxes."""
    t = DT * np.arange(frames)
    pose = np.column_stack([speed * t, np.zeros(frames), np.zeros(frames)])[None]
    agents = np.zeros((frames, 0, 5)) if agents is None else agents
    index = np.arange(frames)[None]
    mask = (index >= start) & (index < frames)
    return Rollout(["log/scene"], ["road"], 0, t[None], pose, pose.copy(), np.ones((1, frames), bool), mask,
                   mask & (index > start), agents[None], np.ones(agents.shape[:2], bool)[None],
                   agent_category=np.zeros(agents.shape[:2], np.int8)[None])


def score(roll: Rollout, arrays: SceneArrays, map_arrays: MapArrays, warnings: list | None = None) -> dict:
    """The per-scene values of ``RolloutScorer.update`` with nuPlan's score (the first scene's)."""
    nuplan = NuplanScorer({"road": shapely_map(map_arrays, map_id="road")}, PACIFICA,
                          warn=(warnings if warnings is not None else []).append)
    scorer = RolloutScorer(PACIFICA, DT, "lateral", nuplan=nuplan)
    scene = EvalScene("log/scene", "road", arrays, START, roll.sim_pose.shape[1])
    return {k: float(v[0]) for k, v in scorer.update(roll, [scene]).items()}


def weighted(progress: float = 1.0, ttc: float = 1.0, speed_limit: float = 1.0, comfort: float = 1.0) -> float:
    """The devkit's weighted average (weighted_average_metric_aggregator, closed_loop_*_weighted_average.yaml)."""
    return (5 * progress + 5 * ttc + 4 * speed_limit + 2 * comfort) / 16


def test_log_replay_on_a_straight_road_under_the_limit_scores_one():
    values = score(rollout(), scene_arrays(), road())
    assert {c: values[c] for c in SUB_METRICS} == dict.fromkeys(SUB_METRICS, 1.0)
    assert values[SCORE_COLUMN] == 1.0
    assert values["nuplan_expert_progress_m"] == pytest.approx(SPEED * 3.0, abs=1e-6)  # 3 s scored at 10 m/s


def test_speeding_by_2_mps_costs_the_devkits_overspeed_integral():
    """speed_limit_compliance = 1 - sum(overspeed) * dt / (2.23 m/s * duration): 31 frames 2 m/s over an 8 m/s
    limit, 3 s long; the ego's speed is the rear axle's, from the central differences of its poses."""
    values = score(rollout(), scene_arrays(), road(speed_limit=8.0))
    expected = 1 - (2.0 * 31 * DT) / (2.23 * 3.0)
    assert values["nuplan_speed_limit"] == pytest.approx(expected, abs=1e-9)
    assert values[SCORE_COLUMN] == pytest.approx(weighted(speed_limit=expected), abs=1e-9)


def test_driving_into_a_static_object_halves_the_score():
    """A traffic cone on the lane 20 m ahead: the ego (the log) drives through it. A collision with a stopped
    track is at fault, and the first static object multiplies by 0.5; its frame has TTC 0."""
    values = score(rollout(), scene_arrays([(20.0, 0.0, 0.5, 0.5)]), road())
    assert values["nuplan_no_at_fault_collisions"] == 0.5 and values["nuplan_at_fault_collisions"] == 1.0
    assert values["nuplan_ttc"] == 0.0
    assert values[SCORE_COLUMN] == pytest.approx(0.5 * weighted(ttc=0.0), abs=1e-12)
    # The same cone on the verge, clear of the ego's box: nothing happens.
    assert score(rollout(), scene_arrays([(20.0, 3.0, 0.5, 0.5)]), road())[SCORE_COLUMN] == 1.0


def test_a_leader_at_the_egos_speed_is_no_time_to_collision_but_a_stopped_one_is():
    """A car 6 m ahead (bumper to bumper) driving at the ego's speed never closes in: TTC is inf, every metric 1.
    Its velocity comes from differences of its boxes: were it taken as 0 the gap would close in 0.6 s < 0.95 s.
    The same car parked, the ego drives into it: at fault, a vehicle, so 0."""
    t = DT * np.arange(FRAMES)
    gap = PACIFICA.centre_offset + PACIFICA.length / 2 + 6.0 + 4.5 / 2
    moving = np.zeros((FRAMES, 1, 5))
    moving[:, 0] = np.column_stack([SPEED * t + gap, np.zeros(FRAMES), np.zeros(FRAMES), np.full(FRAMES, 4.5),
                                    np.full(FRAMES, 1.8)])
    assert score(rollout(agents=moving), scene_arrays(), road())[SCORE_COLUMN] == 1.0
    parked = moving.copy()
    parked[:, 0, 0] = gap + 10.0
    values = score(rollout(agents=parked), scene_arrays(), road())
    assert values["nuplan_no_at_fault_collisions"] == 0.0 and values[SCORE_COLUMN] == 0.0


def test_track_velocities_are_central_differences_one_sided_at_gaps():
    xy = np.array([[0.0, 0], [1, 0], [3, 0], [9, 9], [7, 0]])[:, None]
    valid = np.array([True, True, True, False, True])[:, None]
    v = track_velocities(xy, valid, DT * np.arange(5))[:, 0, 0]
    np.testing.assert_allclose(v, [10.0, 15.0, 20.0, 0.0, 0.0])  # the last is a single sighting


def test_fallbacks_score_as_documented_and_warn_once_per_evaluation():
    """No speed limit: speed_limit_compliance 1 however fast; the expert in no lane: progress 1 (no route);
    fewer than 4 scored frames: NaN. Each kind warns once however many rollouts take it."""
    warnings: list[str] = []
    nuplan = NuplanScorer({"road": shapely_map(road(speed_limit=np.nan), map_id="road"),
                           "far": shapely_map(road(offset_y=100.0), map_id="far")}, PACIFICA, warn=warnings.append)
    scorer = RolloutScorer(PACIFICA, DT, "lateral", nuplan=nuplan)
    fast = rollout(speed=30.0)
    for _ in range(2):
        values = scorer.update(fast, [EvalScene("log/scene", "road", scene_arrays(), START, FRAMES)])
        assert values["nuplan_speed_limit"][0] == 1.0
    far = replace_map(rollout(), "far")
    values = scorer.update(far, [EvalScene("log/scene", "far", scene_arrays(), START, FRAMES)])
    assert values["nuplan_progress"][0] == 1.0 and values["nuplan_making_progress"][0] == 1.0
    short = rollout(frames=START + 3)
    values = scorer.update(short, [EvalScene("log/scene", "road", scene_arrays(), START, START + 3)])
    assert all(np.isnan(values[c][0]) for c in COLUMNS)
    assert len(warnings) == 3 and all(w.startswith("nuPlan score: scene log/scene: ") for w in warnings)
    assert sorted(nuplan.fallbacks) == ["no_route", "no_speed_limit", "too_short"]
    merged = merge_fallbacks([nuplan.fallbacks, {"no_route": ["other/scene", "log/scene"]}])
    assert merged["no_route"] == ["log/scene", "other/scene"]
    lines = fallback_warnings(merged, 7)
    assert len(lines) == 3 and any(line.startswith("nuPlan score: 2 of 7 scenes (first: log/scene)") for line in lines)


def replace_map(roll: Rollout, map_id: str) -> Rollout:
    roll.map_ids = [map_id]
    return roll


def test_shards_without_lane_polygons_are_a_one_line_error():
    lyft = MapArrays(np.zeros((1, 20, 6)), np.zeros(1, bool), {"a": 0}, np.zeros((0, 13, 2)),
                     lane_polygons=np.array([None], object))
    with pytest.raises(InputError, match="no lane polygons"):
        NuplanScorer.from_maps({"m": lyft}, {}, PACIFICA, ["m"])
    with pytest.raises(ValueError, match="needs the rollout's scenes"):
        RolloutScorer(PACIFICA, DT, "lateral", nuplan=NuplanScorer({}, PACIFICA)).update(rollout())


def test_the_report_averages_scenes_per_seed_and_bootstraps_over_scenes():
    assert [c for c, _ in report.NUPLAN_SUB_METRICS] == list(SUB_METRICS)  # report.py repeats the names
    assert report.NUPLAN_SCORE == SCORE_COLUMN
    rows = pd.DataFrame({"scene_id": ["a", "b", "c"] * 2, "seed": [0] * 3 + [1] * 3,
                         SCORE_COLUMN: [1.0, 0.5, np.nan, 0.0, 0.5, 1.0], "nuplan_ttc": [1, 0, 1, 0, 0, 1.0]})
    out = report.nuplan_summary(rows)
    assert out["cls_nr"] == pytest.approx((0.75 + 0.5) / 2) and out["cls_nr_std"] == pytest.approx(np.std(
        [0.75, 0.5], ddof=1))
    assert out["cls_nr_scenes"] == 5 and out["cls_nr_scene_mean"] == pytest.approx(3.0 / 5)
    lo, hi = out["cls_nr_ci"]
    assert 0.0 <= lo < out["cls_nr_scene_mean"] < hi <= 1.0
    assert out["nuplan_ttc"] == pytest.approx((2 / 3 + 1 / 3) / 2)
    assert report.nuplan_summary(rows, "cls_path_idm").keys() == {k.replace("cls_nr", "cls_path_idm") for k in out}
    assert report.nuplan_summary(rows.drop(columns=SCORE_COLUMN)) == {}


def test_a_nuplan_evaluation_reports_cls_nr_and_its_sub_metrics(cfg_eval, tmp_path):
    evaluate(cfg_eval(tmp_path, "nuplan", "policy=constant_velocity", "num_scenes=3", "simulation.horizon_s=4.0"))
    out = json.loads((tmp_path / "report.json").read_text())
    per_scene = pd.read_csv(tmp_path / "per_scene.csv")
    references = pd.read_csv(tmp_path / "per_scene_references.csv")
    assert len(per_scene) == 3 and set(COLUMNS) <= set(per_scene.columns) <= set(references.columns) | {"policy"}
    for summary in (out, out["references"]["log_replay"]):
        assert summary["cls_nr_scenes"] == 3
        for key in ("cls_nr", *SUB_METRICS):
            assert 0.0 <= summary[key] <= 1.0, key
    assert out["cls_nr"] == pytest.approx(per_scene[SCORE_COLUMN].mean(), abs=1e-4)  # the CSV rounds to 4 digits
    assert out["references"]["log_replay"]["cls_nr"] == pytest.approx(references[SCORE_COLUMN].mean(), abs=1e-4)
    assert out["references"]["log_replay"]["nuplan_progress"] == 1.0  # the log is its own expert
    for key in ("collision_pct", "offroad_pct", "discomfort_pct", "l2_m"):  # the existing keys stay
        assert key in out
    md = (tmp_path / "report.md").read_text()
    assert "## nuPlan's closed-loop score (CLS-NR)" in md and "| log_replay (reference) | " in md.split("CLS-NR")[-1]


def test_lyft_reports_no_score_and_refuses_one_in_one_line(cfg_eval, shards, tmp_path):
    out = json.loads((evaluate(cfg_eval(tmp_path / "off", "lyft", "policy=log_replay", "split=train",
                                        "num_scenes=1")) / "report.json").read_text())
    assert "cls_nr" not in out and SCORE_COLUMN not in pd.read_csv(tmp_path / "off" / "per_scene.csv")
    proc = subprocess.run([sys.executable, "evaluate.py", "policy=log_replay", "split=train", "num_scenes=1",
                           f"paths.shards_dir={shards}", "wandb.enabled=false", "simulation.nuplan_score=true",
                           f"hydra.run.dir={tmp_path / 'on'}"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and "no lane polygons" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("controller, sentence", [
    ("perfect", "Poses are placed on the plan: no LQR tracker"),
    ("lqr", "The ego follows the plan through the devkit's LQR tracker and kinematic bicycle")])
def test_the_score_section_says_which_controller_drove(controller, sentence):
    md = "\n".join(report._nuplan_rows({"cls_nr": 0.5}, {"policy": "idm", "ego_controller": controller}, {}))
    assert sentence in md and "log-replayed agents" in md

"""The paired comparison command on hand-written run folders with known counts: exact McNemar and the paired
tests per metric, reference policies by suffix, how seeds pair, and its one-line refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipelines.tables.compare import main

ROOT = Path(__file__).resolve().parents[2]
SCENES = [f"scene_{i:02d}" for i in range(10)]


def scene_rows(collision, offroad, l2, seed: int = 0, scenes=SCENES) -> pd.DataFrame:
    """per_scene.csv's columns as evaluate.py writes them (Lyft: off-road is the lateral definition)."""
    n = len(scenes)
    return pd.DataFrame({"scene_id": scenes, "seed": seed, "collision": collision, "offroad_lateral": offroad,
                         "offroad_l5kit": 0.0, "discomfort": np.linspace(1.0, 2.0, n), "comfort_violation": 0.0,
                         "l2": l2, "first_collision_s": np.where(np.asarray(collision) > 0, 3.5, np.nan),
                         "offroad": offroad})


def write_run(folder: Path, policy: str, rows: pd.DataFrame, dataset: str = "lyft",
              references: dict[str, pd.DataFrame] | None = None) -> Path:
    """A run folder as evaluate.py leaves it: report.json (only what the command reads), per_scene.csv and, with
    references, per_scene_references.csv."""
    folder.mkdir(parents=True)
    references = references or {}
    (folder / "report.json").write_text(json.dumps({"mode": "closed_loop", "policy": policy, "dataset": dataset,
                                                    "split": "validate", "references": {r: {} for r in references}}))
    rows.to_csv(folder / "per_scene.csv", index=False)
    if references:
        pd.concat([r.assign(policy=name) for name, r in references.items()]).to_csv(
            folder / "per_scene_references.csv", index=False)
    return folder


def by_metric(path: Path) -> dict[str, dict]:
    return {m["metric"]: m for m in json.loads(path.read_text())["metrics"]}


def test_six_scenes_failed_only_by_a_make_b_better(tmp_path, capsys):
    # A collides on scenes 0-7, B on 6-7 only: 6 discordant scenes, all one way. Off-road: 2 vs 1 discordant.
    a_collision = [1, 1, 1, 1, 1, 1, 1, 1, 0, 0]
    b_collision = [0, 0, 0, 0, 0, 0, 1, 1, 0, 0]
    a_offroad, b_offroad = [1, 1, 0, 0, 0, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0, 0, 0, 0, 0]
    l2_b = np.linspace(0.5, 1.4, 10)
    a = write_run(tmp_path / "a", "physvarmix", scene_rows(a_collision, a_offroad, l2_b + 0.25).assign(
        collision_rear=[1, 0, 0, 0, 0, 0, 0, 0, 0, 0]))
    b = write_run(tmp_path / "b", "bc_perturb", scene_rows(b_collision, b_offroad, l2_b).assign(
        collision_rear=0))
    assert main([str(a), str(b), "--json", str(tmp_path / "out.json")]) == 0
    metrics = by_metric(tmp_path / "out.json")
    collision = metrics["collision_pct"]
    assert collision["p"] == 0.03125 and collision["verdict"] == "B better" and collision["n"] == 10
    assert (collision["a"], collision["b"], collision["diff"]) == pytest.approx((80.0, 20.0, 60.0))
    assert (collision["failed_only_in_a"], collision["failed_only_in_b"]) == (6, 0)
    assert collision["ci"][0] > 0.0
    offroad = metrics["offroad_pct"]
    assert offroad["p"] == 1.0 and offroad["verdict"] == "not separated"  # 2 vs 1: 2 * P(X <= 1 | 3, 1/2) = 1
    l2 = metrics["l2_m"]  # A 0.25 m worse on every scene: the rank test's exact p is 2 / 2^10
    assert l2["diff"] == pytest.approx(0.25) and l2["ci"] == pytest.approx([0.25, 0.25])
    assert l2["p_wilcoxon"] == pytest.approx(2 / 1024) and l2["verdict"] == "B better"
    assert metrics["discomfort_pct"]["p"] == 1.0 and metrics["discomfort_pct"]["verdict"] == "not separated"
    assert metrics["collision_rear_pct"]["kind"] == "rate"  # a 0/1 column the list does not name is a rate
    assert "first_collision_s" not in {m.removesuffix("_pct") for m in metrics}
    assert list(metrics)[:4] == ["collision_pct", "offroad_pct", "discomfort_pct", "l2_m"]  # Table 1's order
    out = capsys.readouterr().out
    assert "| Collision % | 80.00 | 20.00 | 60.00 (" in out
    assert "| 0.0312 (failed by A only 6, B only 0) | exact McNemar | 10 | B better |" in out


def test_a_reference_policy_is_picked_by_suffix(tmp_path, capsys):
    model = scene_rows([0] * 10, [0] * 10, np.full(10, 1.0))
    cv = scene_rows([1] * 7 + [0] * 3, [0] * 10, np.full(10, 5.0))
    oracle = scene_rows([0] * 10, [0] * 10, 0.0)
    run = write_run(tmp_path / "run", "physvarmix", model, references={"constant_velocity": cv, "log_replay": oracle})
    assert main([f"{run}:constant_velocity", str(run), "--json", str(tmp_path / "out.json")]) == 0
    result = json.loads((tmp_path / "out.json").read_text())
    assert result["a"] == {"run": f"{run}:constant_velocity", "policy": "constant_velocity"}
    metrics = by_metric(tmp_path / "out.json")
    assert metrics["collision_pct"]["a"] == 70.0 and metrics["collision_pct"]["p"] == pytest.approx(2 / 128)
    assert metrics["collision_pct"]["verdict"] == "B better"
    assert main([f"{run}:physvarmix", f"{run}:log_replay"]) == 0  # the run's own policy by name, too
    assert "| L2 m | 1.00 | 0.00 |" in capsys.readouterr().out


def test_seeds_pair_by_scene_and_repeated_rollouts_count_once(tmp_path):
    rows = scene_rows([1] * 6 + [0] * 4, [0] * 10, np.full(10, 1.0))
    other = scene_rows([0] * 10, [0] * 10, np.full(10, 1.0))
    a = write_run(tmp_path / "a", "physvarmix", pd.concat([rows.assign(seed=s) for s in (0, 1, 2)]))
    b = write_run(tmp_path / "b", "constant_velocity", other.assign(seed=5))
    assert main([str(a), str(b), "--json", str(tmp_path / "out.json")]) == 0
    result = json.loads((tmp_path / "out.json").read_text())
    assert result["paired_on"] == ["scene_id"] and by_metric(tmp_path / "out.json")["collision_pct"]["n"] == 10
    assert any("repeats one rollout" in n for n in result["notes"]) and any("seed 5" in n for n in result["notes"])
    varied = pd.concat([rows.assign(seed=0), rows.assign(seed=1, l2=2.0)])  # seeds that differ are all paired
    c = write_run(tmp_path / "c", "physvarmix", varied)
    d = write_run(tmp_path / "d", "physvarmix", pd.concat([other.assign(seed=s) for s in (0, 1)]))
    assert main([str(c), str(d), "--json", str(tmp_path / "cd.json")]) == 0
    paired = json.loads((tmp_path / "cd.json").read_text())
    assert paired["paired_on"] == ["scene_id", "seed"] and by_metric(tmp_path / "cd.json")["collision_pct"]["n"] == 20
    assert main([str(b), str(c), "--json", str(tmp_path / "bc.json")]) == 0  # one rollout beside two seeds
    spread = json.loads((tmp_path / "bc.json").read_text())
    assert spread["paired_on"] == ["scene_id", "seed"] and "A has one rollout per scene (seed 5)" in spread["notes"][0]
    collision = by_metric(tmp_path / "bc.json")["collision_pct"]
    assert (collision["n"], collision["failed_only_in_b"], collision["p"]) == (20, 12, pytest.approx(2 / 4096))


def one_line_error(capsys, *argv: str) -> str:
    assert main(list(argv)) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    return err[0]


def test_runs_on_different_scenes_are_refused_in_one_line(tmp_path):
    a = write_run(tmp_path / "a", "physvarmix", scene_rows([0] * 10, [0] * 10, 1.0))
    b = write_run(tmp_path / "b", "physvarmix", scene_rows([0] * 11, [0] * 11, 1.0,
                                                           scenes=SCENES[1:] + ["scene_10", "scene_11"]))
    proc = subprocess.run([sys.executable, "-m", "pipelines.tables.compare", str(a), str(b)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stdout == ""
    assert proc.stderr == (f"error: RUN_A ({a}) and RUN_B ({b}) were evaluated on different scenes: 1 only in A "
                           "(first: scene_00), 2 only in B (first: scene_10, scene_11)\n")


def test_bad_runs_are_one_line_errors(tmp_path, capsys):
    rows = scene_rows([0] * 10, [0] * 10, 1.0)
    run = write_run(tmp_path / "run", "physvarmix", rows, references={"constant_velocity": rows})
    nuplan = write_run(tmp_path / "nuplan", "physvarmix", rows, dataset="nuplan")
    assert "no such evaluation run folder" in one_line_error(capsys, str(tmp_path / "nope"), str(run))
    assert f"{run}: no policy 'magic' was evaluated there (its policies: physvarmix, constant_velocity)" in \
        one_line_error(capsys, str(run), f"{run}:magic")
    assert "is an evaluation on lyft and RUN_B" in one_line_error(capsys, str(run), str(nuplan))
    (run / "per_scene.csv").unlink()
    assert f"{run}: no per_scene.csv" in one_line_error(capsys, str(run), str(nuplan))
    for name, seeds in (("seeds01", (0, 1)), ("seeds23", (2, 3))):
        write_run(tmp_path / name, "physvarmix", pd.concat([rows.assign(seed=s, l2=float(s)) for s in seeds]))
    error = one_line_error(capsys, str(tmp_path / "seeds01"), str(tmp_path / "seeds23"))
    assert "was evaluated with seeds [0, 1] and RUN_B" in error and "compare runs of the same seeds" in error


def test_nuplan_scores_are_higher_better(tmp_path):
    # A makes progress on every scene, B on 3: 7 scenes failed by B only. A's score is above B's on every scene.
    zeros = [0] * 10
    b_score = np.linspace(0.3, 0.7, 10)
    a = write_run(tmp_path / "a", "physvarmix", scene_rows(zeros, zeros, np.ones(10)).assign(
        nuplan_making_progress=1.0, nuplan_score=b_score + 0.2), dataset="nuplan")
    b = write_run(tmp_path / "b", "constant_velocity", scene_rows(zeros, zeros, np.ones(10)).assign(
        nuplan_making_progress=[1.0, 1.0, 1.0] + [0.0] * 7, nuplan_score=b_score), dataset="nuplan")
    assert main([str(a), str(b), "--json", str(tmp_path / "out.json")]) == 0
    metrics = by_metric(tmp_path / "out.json")
    progress = metrics["nuplan_making_progress"]
    assert progress["higher_is_better"] and progress["kind"] == "rate"
    assert (progress["failed_only_in_a"], progress["failed_only_in_b"]) == (0, 7)
    assert progress["p"] == pytest.approx(2 * 0.5 ** 7) and progress["verdict"] == "A better"
    assert progress["a"] == 100.0 and progress["b"] == 30.0
    score = metrics["nuplan_score"]
    assert score["kind"] == "mean" and score["diff"] == pytest.approx(0.2) and score["verdict"] == "A better"
    assert metrics["collision_pct"]["verdict"] == "not separated" and not metrics["collision_pct"]["higher_is_better"]

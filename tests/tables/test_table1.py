"""Table 1: the paper's rows and order from evaluation reports, the references, Table 1's parameter counts, the
nuPlan score columns (CLS-NR, CLS-R), and make table1's driver end to end on the small sample (train.py and
evaluate.py processes, resume, a failed run, the second evaluation for CLS-R)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import binomtest
from train_helpers import SMALL_DATA, TINY_BASELINES

from pipelines.statistics import bootstrap_interval
from pipelines.tables import make_table1 as driver
from pipelines.tables import table1
from pipelines.tables.__main__ import main as tables
from pipelines.tables.make_table1 import REACTIVE, evaluate_command
from pipelines.tables.make_table1 import main as make_table1


def report(root, policy: str, dataset: str, seed: int, collision: float, l2: float, cv_collision: float = 60.0,
           trained_on: str | None = None):
    """A training run's closed-loop report.json as evaluate.py writes it (the fields Table 1 reads)."""
    run = root / (trained_on or dataset) / policy / f"seed{seed}"
    (run / "closed_loop").mkdir(parents=True)
    (run / "config_resolved.yaml").write_text("trainer:\n  max_steps: 1000\n")  # as train.py saves it
    metrics = {"collision_pct": collision, "offroad_pct": 10.0, "discomfort_pct": 1.0, "l2_m": l2}
    references = {"constant_velocity": {"collision_pct": cv_collision, "offroad_pct": 50.0, "discomfort_pct": 0.0,
                                        "l2_m": 20.0},
                  "log_replay": {"collision_pct": 0.0, "offroad_pct": 0.0, "discomfort_pct": 0.0, "l2_m": 0.0}}
    (run / "closed_loop" / "report.json").write_text(json.dumps({
        "mode": "closed_loop", "policy": policy, "dataset": dataset, "train_dataset": trained_on or dataset,
        "train_seed": seed, "train_run": str(run),
        "num_params": 98_733, "references": references, **metrics}))


def test_steps_come_from_the_report_so_copied_reports_keep_them(tmp_path):
    report(tmp_path, "bc_perturb", "lyft", 0, 10.0, 1.0)
    path = tmp_path / "lyft" / "bc_perturb" / "seed0" / "closed_loop" / "report.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "train_steps": 500}))
    assert table1.training_steps(json.loads(path.read_text())) == 500  # not the run config's 1000
    (path.parent.parent / "config_resolved.yaml").unlink()  # the run folder gone, as for a report copied elsewhere
    assert table1.training_steps(json.loads(path.read_text())) == 500
    older = {k: v for k, v in json.loads(path.read_text()).items() if k != "train_steps"}
    assert table1.training_steps(older) is None  # a report from before train_steps, its run gone: unknown


def test_rows_in_the_papers_order_with_mean_std_and_references(tmp_path):
    for seed, (c, l2) in enumerate([(10.0, 1.0), (20.0, 2.0), (30.0, 6.0)]):
        report(tmp_path, "bc_perturb", "lyft", seed, c, l2)
    report(tmp_path, "ccil", "nuplan", 0, 5.0, 3.0, cv_collision=40.0)
    report(tmp_path, "bc_perturb", "lyft", 3, 99.0, 99.0, trained_on="nuplan")  # a transfer evaluation: no row
    rows = table1.summarise(tmp_path, count_params=False)
    labels = [(r["label"], r["dataset"]) for r in rows]
    assert labels[:3] == [("Raster-perturb", "lyft"), ("BC-perturb", "lyft"), ("UrbanDriver", "lyft")]
    assert labels[6:9] == [("PhysVarMix", "lyft"), ("Constant velocity", "lyft"), ("Log replay", "lyft")]
    assert labels[9] == ("LaneGCN-perturb", "nuplan") and labels[-1] == ("Log replay", "nuplan")
    bc = rows[1]
    # mean and population std of (10, 20, 30) and (1, 2, 6), by hand: 20 +/- 8.165, 3 +/- 2.160
    assert bc["cells"]["collision_pct"] == pytest.approx((20.0, 8.16497), abs=1e-4)
    assert bc["cells"]["l2_m"] == pytest.approx((3.0, 2.16025), abs=1e-4)
    assert bc["seeds"] == [0, 1, 2] and bc["run_params"] == [98_733] and bc["steps"] == [1000]
    cv_lyft, cv_nuplan = rows[7], rows[-2]
    assert cv_lyft["cells"]["collision_pct"] == (60.0, 0.0) and cv_nuplan["cells"]["collision_pct"] == (40.0, 0.0)
    physvarmix_lyft = rows[6]
    assert physvarmix_lyft["runs"] == 0 and physvarmix_lyft["status"] == "no finished run"
    md = table1.markdown(rows)
    assert ("| BC-perturb | lyft | 1.8M |  | 0.10M | 20.00 ± 8.16 | 10.00 ± 0.00 | 1.00 ± 0.00 | 3.00 ± 2.16 | -- | "
            "-- | 0,1,2 | 1000 |") in md  # CLS-NR, CLS-R: no nuPlan score on Lyft
    tex = table1.latex(rows)
    assert r"20.00\,$\pm$\,8.16" in tex and r"\#Params" in tex and tex.count(r"\midrule") == 2


@pytest.mark.parametrize("row", [r for r in table1.ROWS if r.available], ids=lambda r: f"{r.policy}-{r.dataset}")
def test_paper_size_parameter_counts_are_within_15_percent_of_table_1(row):
    table1_count = float(row.table1_params.rstrip("M")) * 1e6
    assert abs(table1.paper_size_params(row.paper_experiment) - table1_count) <= 0.15 * table1_count


def test_each_row_is_evaluated_on_its_own_dataset(tmp_path):
    for row in table1.ROWS:
        assert f"dataset={row.dataset}" in evaluate_command(row, tmp_path, 10, [])
        reactive = evaluate_command(row, tmp_path, 10, ["x=1"], reactive=True)
        assert f"hydra.run.dir={tmp_path / 'closed_loop_r'}" in reactive and reactive[-3:] == [*REACTIVE, "x=1"]


def test_the_tables_command_writes_markdown_latex_and_figure(tmp_path):
    report(tmp_path, "bc_perturb", "lyft", 0, 10.0, 1.0)
    assert tables([str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    assert "| BC-perturb | lyft |" in (tmp_path / "out" / "table1.md").read_text()
    assert (tmp_path / "out" / "table1.tex").is_file() and (tmp_path / "out" / "table1.png").stat().st_size > 10_000


def test_make_table1_trains_evaluates_resumes_and_names_a_failed_run(shards, tmp_path, capsys):
    tiny = [o for o in TINY_BASELINES["bc_perturb"] if not o.startswith("experiment=")]
    train_args = [f"paths.shards_dir={shards}", *SMALL_DATA, *tiny, "trainer.max_steps=2",
                  "trainer.val_check_interval=2", "logger=csv", "callbacks.progress.refresh_rate=0"]
    eval_args = [f"paths.shards_dir={shards}", "wandb.enabled=false", "simulation.horizon_s=1.0"]
    argv = ["--out", str(tmp_path), "--rows", "bc_perturb", "--num-scenes", "1",
            *[f"--train-arg={a}" for a in train_args], *[f"--eval-arg={a}" for a in eval_args]]
    assert make_table1([*argv, "--seeds", "0"]) == 0
    run = tmp_path / "lyft" / "bc_perturb" / "seed0"
    result = json.loads((run / "closed_loop" / "report.json").read_text())
    assert result["policy"] == "bc_perturb" and result["train_seed"] == 0 and result["dataset"] == "lyft"
    assert "| BC-perturb | lyft | 1.8M | 1.86M |" in (tmp_path / "table1.md").read_text()
    logs = (run / "train.log").read_text(), (run / "closed_loop.log").read_text()
    # a rerun with a bad setting: seed 0 is finished and kept, seed 1 fails and is named, the table is still written
    assert make_table1([*argv, "--seeds", "0", "1", "--train-arg=model.optim.lr=-1"]) == 1
    assert ((run / "train.log").read_text(), (run / "closed_loop.log").read_text()) == logs
    failed_log = tmp_path / "lyft" / "bc_perturb" / "seed1" / "train.log"
    assert f"BC-perturb (lyft, seed 1): train.py exited 1, see {failed_log}" in capsys.readouterr().err
    assert "model.optim.lr must be a positive number" in failed_log.read_text()


def per_scene(report_dir, collisions: list[int], l2: list[float], references: dict | None = None) -> None:
    """The per_scene.csv (and per_scene_references.csv) evaluate.py writes beside a report.json."""
    def rows(c, d):
        return pd.DataFrame({"scene_id": [f"s{i}" for i in range(len(c))], "seed": 0, "collision": c, "l2": d,
                             "discomfort": 1.0, "offroad": 0.0})
    rows(collisions, l2).to_csv(report_dir / "per_scene.csv", index=False)
    if references:
        pd.concat([rows(c, d).assign(policy=name) for name, (c, d) in references.items()]).to_csv(
            report_dir / "per_scene_references.csv", index=False)


def test_cells_carry_the_interval_over_the_pooled_scenes_of_all_seeds(tmp_path):
    cv = {"constant_velocity": ([1] * 6 + [0] * 4, [20.0] * 10), "log_replay": ([0] * 10, [0.0] * 10)}
    for seed, (c, l2) in enumerate([(10.0, 1.0), (20.0, 2.0), (30.0, 6.0)]):
        report(tmp_path, "bc_perturb", "lyft", seed, c, l2)
        failed = seed + 1  # 1, 2 and 3 of 10 scenes: 6 of the 30 pooled
        per_scene(tmp_path / "lyft" / "bc_perturb" / f"seed{seed}" / "closed_loop", [1] * failed + [0] * (10 - failed),
                  [l2] * 10, cv)
    report(tmp_path, "ccil", "nuplan", 0, 5.0, 3.0)  # no per_scene.csv: no interval
    rows = table1.summarise(tmp_path, count_params=False)
    bc, cv_lyft = rows[1], rows[7]
    ccil = next(r for r in rows if r["label"] == "CCIL" and r["dataset"] == "nuplan")
    wilson = binomtest(6, 30).proportion_ci(method="wilson")
    assert bc["scenes"]["collision_pct"][:2] == (6, 30)
    assert bc["scenes"]["collision_pct"][3] == pytest.approx((100 * wilson.low, 100 * wilson.high))
    failed, n, mean, (lo, hi) = bc["scenes"]["l2_m"]
    assert (failed, n, mean) == (None, 30, pytest.approx(3.0)) and 1.0 <= lo < 3.0 < hi <= 6.0
    assert cv_lyft["scenes"]["collision_pct"][:2] == (6, 10)  # one report's references: the scenes once
    assert ccil["runs"] == 1 and ccil["scenes"]["collision_pct"] is None
    md = table1.markdown(rows)
    cell = f"20.00 ± 8.16 (6/30, {100 * wilson.low:.1f}-{100 * wilson.high:.1f})"
    assert f"| BC-perturb | lyft | 1.8M |  | 0.10M | {cell} |" in md
    assert "| CCIL | nuplan | 1.5M |  | 0.10M | 5.00 ± 0.00 | 10.00 ± 0.00 |" in md
    assert "mean ± std (population) over training seeds" in md and "Wilson 95 % interval" in md
    tex = table1.latex(rows)
    assert f"(6/30, {100 * wilson.low:.1f}--{100 * wilson.high:.1f})" in tex and tex.startswith("% Cells:")


def test_verdicts_pair_each_scene_averaged_over_seeds(tmp_path):
    """BC-perturb fails none of 10 scenes where constant velocity fails 8 (sign test: 2 * 0.5^8 = 0.0078, better),
    its L2 is lower on every scene (exact Wilcoxon, 10 of one sign: 2 / 2^10 = 0.00195, better); PhysVarMix fails
    scenes 0-2 in seed 0 only (each a share 1/3 of seeds; 3 discordant scenes: p = 0.25, not separated from
    BC-perturb) and ties constant velocity's L2 nowhere (worse on all 10: 0.00195)."""
    cv = {"constant_velocity": ([1] * 8 + [0] * 2, [20.0 + i for i in range(10)]), "log_replay": ([0] * 10, [0.0] * 10)}
    for seed in range(3):
        report(tmp_path, "bc_perturb", "lyft", seed, 0.0, 1.0)
        per_scene(tmp_path / "lyft" / "bc_perturb" / f"seed{seed}" / "closed_loop", [0] * 10,
                  [1.0 + 0.1 * i for i in range(10)], cv)
        report(tmp_path, "physvarmix", "lyft", seed, 10.0, 30.0)
        per_scene(tmp_path / "lyft" / "physvarmix" / f"seed{seed}" / "closed_loop",
                  [1] * 3 + [0] * 7 if seed == 0 else [0] * 10, [30.0 + i for i in range(10)], cv)
    rows = table1.summarise(tmp_path, count_params=False)
    bc, physvarmix = rows[1], rows[6]
    assert bc["verdicts"]["constant velocity"]["collision_pct"] == ("better", pytest.approx(2 * 0.5 ** 8), 10)
    assert bc["verdicts"]["constant velocity"]["l2_m"] == ("better", pytest.approx(2 / 2 ** 10), 10)
    assert bc["verdicts"]["PhysVarMix"]["collision_pct"] == ("not separated", pytest.approx(0.25), 10)
    assert physvarmix["verdicts"]["constant velocity"]["l2_m"] == ("worse", pytest.approx(2 / 2 ** 10), 10)
    assert "PhysVarMix" not in physvarmix["verdicts"]  # not against itself
    md = table1.markdown(rows)
    assert "| BC-perturb | lyft | constant velocity | 10 | better (p 0.008) |" in md
    assert "| BC-perturb | lyft | PhysVarMix | 10 | not separated (p 0.250) |" in md


def test_planner_rows_and_the_cls_nr_column(tmp_path):
    """The IDM planner's evaluation (no training run) is a nuPlan row with its paired verdicts; CLS-NR is the mean
    over seeds of report.json's ``cls_nr`` with the bootstrap interval of the pooled per-scene ``nuplan_score``."""
    cv = {"constant_velocity": ([1] * 8 + [0] * 2, [20.0] * 10), "log_replay": ([0] * 10, [0.0] * 10)}
    scores = [0.5 + 0.05 * i for i in range(10)]
    for seed, cls in enumerate((0.6, 0.8)):
        report(tmp_path, "physvarmix", "nuplan", seed, 20.0, 2.0)
        folder = tmp_path / "nuplan" / "physvarmix" / f"seed{seed}" / "closed_loop"
        per_scene(folder, [0] * 10, [2.0] * 10, cv)
        rows = pd.read_csv(folder / "per_scene.csv").assign(nuplan_score=scores)
        rows.to_csv(folder / "per_scene.csv", index=False)
        data = json.loads((folder / "report.json").read_text())
        (folder / "report.json").write_text(json.dumps({**data, "cls_nr": cls}))
    planner = tmp_path / "nuplan" / "idm" / "closed_loop"
    planner.mkdir(parents=True)
    (planner / "report.json").write_text(json.dumps({
        "mode": "closed_loop", "policy": "idm", "dataset": "nuplan", "num_params": 0, "cls_nr": 0.9,
        "collision_pct": 0.0, "offroad_pct": 0.0, "discomfort_pct": 0.0, "l2_m": 5.0,
        "references": {"constant_velocity": {"collision_pct": 80.0, "offroad_pct": 50.0, "discomfort_pct": 0.0,
                                             "l2_m": 20.0}}}))
    per_scene(planner, [0] * 10, [5.0] * 10, cv)
    pd.read_csv(planner / "per_scene.csv").assign(nuplan_score=0.95).to_csv(planner / "per_scene.csv", index=False)
    rows = table1.summarise(tmp_path, count_params=False)
    idm = next(r for r in rows if r["label"] == "IDM planner")
    physvarmix = next(r for r in rows if r["label"] == "PhysVarMix" and r["dataset"] == "nuplan")
    assert idm["kind"] == "planner" and idm["runs"] == 1 and idm["dataset"] == "nuplan"
    # the planner fails none of the 8 scenes constant velocity fails: sign test 2 * 0.5^8
    assert idm["verdicts"]["constant velocity"]["collision_pct"] == ("better", pytest.approx(2 * 0.5 ** 8), 10)
    # a higher score than PhysVarMix's on 9 scenes, tied on one (which Wilcoxon drops): 2 / 2^9
    assert idm["verdicts"]["PhysVarMix"]["cls"] == ("better", pytest.approx(2 / 2 ** 9), 10)
    assert idm["verdicts"]["constant velocity"]["cls"] is None
    assert physvarmix["scores"]["cls_nr"] == pytest.approx((0.7, 0.1))  # population std of (0.6, 0.8)
    _, n, mean, (lo, hi) = physvarmix["scores"]["cls_nr_scenes"]
    assert n == 20 and mean == pytest.approx(np.mean(scores)) and lo < mean < hi
    assert next(r for r in rows if r["label"] == "PDM-Closed")["runs"] == 0
    md = table1.markdown(rows)
    assert "| IDM planner | nuplan |" in md and "| 0.90 ± 0.00 (0.95, 0.95-0.95) |" in md and "CLS-NR" in md
    assert "| IDM planner | nuplan | PhysVarMix | 10 |" in md and md.count("better (p 0.004)") == 1


def test_make_table1_evaluates_a_planner_once_and_resumes(shards, tmp_path):
    argv = ["--out", str(tmp_path), "--rows", "idm", "--datasets", "nuplan", "--num-scenes", "1",
            f"--eval-arg=paths.shards_dir={shards}", "--eval-arg=wandb.enabled=false", "--eval-arg=logs=null",
            f"--eval-arg=dataset.maps_root={shards.parent / 'sample' / 'nuplan' / 'maps'}",
            "--eval-arg=simulation.horizon_s=1.0"]  # the small sample's one log is in no log split
    assert make_table1(argv) == 0
    run = tmp_path / "nuplan" / "idm"
    result = json.loads((run / "closed_loop" / "report.json").read_text())
    assert result["policy"] == "idm" and result["num_scenes"] == 1 and "cls_nr" in result
    reactive = json.loads((run / "closed_loop_r" / "report.json").read_text())  # the second evaluation, CLS-R
    assert reactive["num_scenes"] == 1 and "cls_r" in reactive and "cls_nr" not in reactive
    assert "| IDM planner | nuplan |" in (tmp_path / "table1.md").read_text()
    logs = (run / "closed_loop.log").read_text(), (run / "closed_loop_r.log").read_text()
    assert make_table1(argv) == 0  # both kept, not evaluated again
    assert ((run / "closed_loop.log").read_text(), (run / "closed_loop_r.log").read_text()) == logs


def test_the_cls_r_column_from_the_runs_second_evaluation(tmp_path):
    """CLS-R is read from ``closed_loop_r/`` beside each run's ``closed_loop/``: the mean and population std over
    seeds of its report's ``cls_r``, the pooled per-scene ``nuplan_score`` in brackets; that report is no run of
    its own, and a row whose runs lack it shows "--"."""
    seed_scores = ([0.3] * 5 + [0.5] * 5, [0.6] * 10)  # pooled: 20 scenes, mean (5 * 0.3 + 5 * 0.5 + 10 * 0.6) / 20
    for seed, (cls_r, scores) in enumerate(zip((0.5, 0.8), seed_scores, strict=True)):
        report(tmp_path, "physvarmix", "nuplan", seed, 20.0, 2.0)
        folder = tmp_path / "nuplan" / "physvarmix" / f"seed{seed}" / "closed_loop_r"
        folder.mkdir()
        data = json.loads((folder.parent / "closed_loop" / "report.json").read_text())
        (folder / "report.json").write_text(json.dumps({**data, "cls_r": cls_r, "reactive_agents": True,
                                                        "reactive_model": "lane_graph"}))
        per_scene(folder, [0] * 10, [2.0] * 10)
        pd.read_csv(folder / "per_scene.csv").assign(nuplan_score=scores).to_csv(folder / "per_scene.csv", index=False)
    report(tmp_path, "ccil", "nuplan", 0, 5.0, 3.0)  # no closed_loop_r: "--"
    rows = table1.summarise(tmp_path, count_params=False)
    physvarmix = next(r for r in rows if r["label"] == "PhysVarMix" and r["dataset"] == "nuplan")
    ccil = next(r for r in rows if r["label"] == "CCIL" and r["dataset"] == "nuplan")
    assert physvarmix["runs"] == 2 and physvarmix["seeds"] == [0, 1]
    assert physvarmix["scores"]["cls_r"] == pytest.approx((0.65, 0.15))  # mean, population std of (0.5, 0.8)
    failed, n, mean, (lo, hi) = physvarmix["scores"]["cls_r_scenes"]
    assert (failed, n, mean) == (None, 20, pytest.approx(0.5))
    assert (lo, hi) == pytest.approx(bootstrap_interval(np.array([0.3] * 5 + [0.5] * 5 + [0.6] * 10)))
    assert 0.3 < lo < 0.5 < hi < 0.6
    assert physvarmix["scores"]["cls_nr"] is None and ccil["scores"]["cls_r"] is None
    md = table1.markdown(rows)
    assert "| CLS-NR | CLS-R | seeds |" in md and "CLS-R with IDM agents along the lane graph" in md
    assert f"| 2.00 ± 0.00 | -- | 0.65 ± 0.15 (0.50, {lo:.2f}-{hi:.2f}) | 0,1 |" in md
    ccil_cells = "5.00 ± 0.00 | 10.00 ± 0.00 | 1.00 ± 0.00 | 3.00 ± 0.00 | -- | -- | 0 |"
    assert f"| CCIL | nuplan | 1.5M |  | 0.10M | {ccil_cells}" in md
    tex = table1.latex(rows)
    assert r"\begin{tabular}{@{}lccccc|cccccc@{}}" in tex and r"L2 (m) & CLS-NR & CLS-R \\" in tex
    assert rf"0.65\,$\pm$\,0.15 (0.50, {lo:.2f}--{hi:.2f})" in tex


def test_no_cls_r_skips_the_second_evaluation_and_lyft_never_gets_one(tmp_path, monkeypatch):
    """evaluate.py's commands only (each writes the report Table 1 reads): a planner gets the CLS-R evaluation
    unless ``--no-cls-r``, later on a rerun without it; a Lyft run never."""
    commands = []

    def run_logged(command, log):
        commands.append(command)
        folder = next(Path(a.removeprefix("hydra.run.dir=")) for a in command if a.startswith("hydra.run.dir="))
        folder.mkdir(parents=True)
        (folder / "report.json").write_text(json.dumps({
            "mode": "closed_loop", "policy": "idm", "dataset": "nuplan", "num_params": 0, "collision_pct": 0.0,
            "offroad_pct": 0.0, "discomfort_pct": 0.0, "l2_m": 5.0, "references": {}}))
        return 0

    monkeypatch.setattr(driver, "run_logged", run_logged)
    argv = ["--out", str(tmp_path), "--rows", "idm", "--datasets", "nuplan"]
    assert make_table1([*argv, "--no-cls-r"]) == 0
    assert len(commands) == 1 and not (tmp_path / "nuplan" / "idm" / "closed_loop_r").exists()
    assert make_table1(argv) == 0  # closed_loop/ kept, closed_loop_r/ added
    assert len(commands) == 2 and commands[1][-2:] == list(REACTIVE)
    assert f"hydra.run.dir={tmp_path / 'nuplan' / 'idm' / 'closed_loop_r'}" in commands[1]
    lyft = next(r for r in table1.ROWS if r.dataset == "lyft")
    assert driver.evaluate(lyft, tmp_path / "lyft", 1, [], "lyft", cls_r=True) is None and len(commands) == 3
    assert not any(a in REACTIVE for a in commands[2])

"""Table 2 aggregation on prepared run folders (what train.py + the evaluation write)."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from PIL import Image

from pipelines.tables import table2
from pipelines.tables.__main__ import main


def prepare(root, row: str | None, seed: int, collision: float, l2: float, finished: bool = True) -> None:
    """A training run folder with its evaluation in closed_loop/ (as make ablations lays them out)."""
    run = root / f"{row}_seed{seed}"
    (run / "closed_loop").mkdir(parents=True)
    if finished:
        (run / "closed_loop" / "report.json").write_text(json.dumps({
            "collision_pct": collision, "offroad_pct": 1.0, "discomfort_pct": 2.0, "l2_m": l2, "ablation_row": row,
            "train_seed": seed}))


def test_rows_in_paper_order_with_mean_and_std(tmp_path, capsys):
    for seed, (c, l2) in enumerate([(3.0, 1.0), (4.0, 2.0), (5.0, 3.0)]):
        prepare(tmp_path, "std_2", seed, c, l2)
    prepare(tmp_path, "wo_mpc", 0, 10.0, 1.5)
    prepare(tmp_path, "wo_mpc", 1, 12.0, 1.5, finished=False)  # a run without a report is not counted
    prepare(tmp_path, None, 0, 99.0, 9.0)  # a checkpoint outside the ablations has no row
    assert main(["--table", "2", str(tmp_path)]) == 0
    md = (tmp_path / "table2.md").read_text().splitlines()
    labels = [line.split(" | ")[0].lstrip("| ") for line in md[2:md.index("")]]  # the table, not what is under it
    assert labels[0] == "Explicit ego features" and labels[-1] == "w/o Auxiliary Losses" and len(labels) == 13
    ours = next(line for line in md if line.startswith("| Augmentation std=2 (Ours)"))
    # mean and population std of (3, 4, 5) and (1, 2, 3), computed by hand
    assert "| 4.00 ± 0.82 | 1.00 ± 0.00 | 2.00 ± 0.00 | 2.00 ± 0.82 | 3 |" in ours
    assert "| 10.00 ± 0.00 |" in next(line for line in md if line.startswith("| w/o MPC Smoothing"))
    assert "| -- | -- | -- | -- | 0 |" in next(line for line in md if line.startswith("| w/o Causal"))
    tex = (tmp_path / "table2.tex").read_text()
    assert r"4.00\,$\pm$\,0.82" in tex and r"\checkmark" in tex
    assert "rows without finished runs" in capsys.readouterr().out


def test_out_folder_is_created(tmp_path):
    prepare(tmp_path / "runs", "std_2", 0, 3.0, 1.0)
    assert main(["--table", "2", str(tmp_path / "runs"), "--out", str(tmp_path / "new" / "tables")]) == 0
    assert "| Augmentation std=2 (Ours)" in (tmp_path / "new" / "tables" / "table2.md").read_text()
    with Image.open(tmp_path / "new" / "tables" / "table2.png") as png:  # the figure beside the table
        assert png.format == "PNG" and png.height > 300


def test_missing_folder_is_a_one_line_error(tmp_path, capsys):
    assert main(["--table", "2", str(tmp_path / "nope")]) == 2
    assert capsys.readouterr().err.strip() == f"error: {tmp_path / 'nope'} is not a directory"


def per_scene(run_dir, collisions: list[int], l2: list[float]) -> None:
    """The per_scene.csv evaluate.py writes beside a report.json."""
    pd.DataFrame({"scene_id": [f"s{i}" for i in range(len(collisions))], "seed": 0, "collision": collisions,
                  "offroad": 0.0, "discomfort": 1.0, "l2": l2}).to_csv(run_dir / "closed_loop" / "per_scene.csv",
                                                                      index=False)


def test_each_row_is_judged_against_ours_on_the_same_scenes(tmp_path):
    """Ours fails scenes 0-7 of 10 in every seed; w/o MPC fails none (sign test over 8 discordant scenes:
    2 * 0.5^8 = 0.0078, better) and its L2 is higher on every scene (exact Wilcoxon, all 10 of one sign:
    2 / 2^10 = 0.00195, worse); std=3 fails scenes 0-1 in seed 0 only (2 scenes differ: p = 0.5, not
    separated); w/o Causal was scored on other scenes, so it gets no verdict."""
    for seed in range(3):
        prepare(tmp_path, "std_2", seed, 80.0, 1.0)
        per_scene(tmp_path / f"std_2_seed{seed}", [1] * 8 + [0] * 2, [1.0 + 0.1 * i for i in range(10)])
        prepare(tmp_path, "std_3", seed, 80.0, 1.0)
        per_scene(tmp_path / f"std_3_seed{seed}", [1] * 10 if seed == 0 else [1] * 8 + [0] * 2,
                  [1.0 + 0.1 * i for i in range(10)])
    prepare(tmp_path, "wo_mpc", 0, 0.0, 3.0)
    per_scene(tmp_path / "wo_mpc_seed0", [0] * 10, [3.0 + i for i in range(10)])
    prepare(tmp_path, "wo_causal", 0, 0.0, 3.0)
    per_scene(tmp_path / "wo_causal_seed0", [0] * 5, [3.0] * 5)
    rows = {r["row"]: r for r in table2.summarise(tmp_path)}
    assert "verdicts" not in rows["std_2"] and "verdicts" not in rows["wo_nms"]  # not against itself; no runs
    assert rows["wo_mpc"]["verdicts"]["collision_pct"] == ("better", pytest.approx(2 * 0.5 ** 8), 10)
    assert rows["wo_mpc"]["verdicts"]["l2_m"] == ("worse", pytest.approx(2 / 2 ** 10), 10)
    assert rows["std_3"]["verdicts"]["collision_pct"] == ("not separated", pytest.approx(0.5), 10)
    assert rows["wo_causal"]["verdicts"]["collision_pct"] is None
    md = table2.markdown(list(rows.values()))
    assert "| w/o MPC Smoothing | Augmentation std=2 (Ours) | 10 | better (p 0.008) |" in md
    assert "| w/o Causal | Augmentation std=2 (Ours) | -- | -- |" in md

"""Table 2 aggregation on prepared run folders (what train.py + the evaluation write)."""

from __future__ import annotations

import json

from PIL import Image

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
    labels = [line.split(" | ")[0].lstrip("| ") for line in md[2:]]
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

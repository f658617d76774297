"""python -m pipelines.ring_road.study at a tiny size: one file per (variant, seed), the three driven modes (MPC, MPC
with its end state carried, no MPC) for PhysVarMix, a rerun that trains nothing, differences paired by seed as the
Student-t formula gives them, and bad input in one line."""

from __future__ import annotations

import json
import math

import pytest
from scipy import stats

from core.config import compose_config
from core.errors import InputError
from pipelines.ring_road import study

TINY = ["trainer.max_steps=5", "evaluation.repetitions=2", "evaluation.steps=5"]


def test_the_study_runs_resumes_and_pairs_by_seed(tmp_path, capsys):
    args = ["--seeds", "0-2", "--variants", "bc_perturb,physvarmix", "--out", str(tmp_path), *TINY]
    assert study.main(args) == 0
    files = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.glob("*/seed_*.json"))
    assert files == [f"{v}/seed_{s}.json" for v in ("bc_perturb", "physvarmix") for s in range(3)]
    first = json.loads((tmp_path / "physvarmix" / "seed_0.json").read_text())
    assert set(first["driven"]) == {"mpc", "mpc_carried", "no_mpc"}
    assert first["overrides"] == ["methods.physvarmix.module.mpc.dt=0.2", *TINY]  # the study's base, then the run's
    times = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*/seed_*.json")}
    assert study.main(args) == 0  # resumes: nothing trained again
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("*/seed_*.json")} == times

    report = json.loads((tmp_path / "summary.json").read_text())
    ours = [json.loads((tmp_path / "physvarmix" / f"seed_{s}.json").read_text())["driven"]["mpc"]["mean_abs_error"]
            for s in range(3)]
    theirs = [json.loads((tmp_path / "bc_perturb" / f"seed_{s}.json").read_text())["driven"]["direct"]
              ["mean_abs_error"] for s in range(3)]
    diffs = [a - b for a, b in zip(ours, theirs, strict=True)]
    mean = sum(diffs) / 3
    sem = math.sqrt(sum((d - mean) ** 2 for d in diffs) / 2 / 3)
    row = report["physvarmix/mpc"]["vs_bc_perturb"]
    assert row["seeds"] == 3 and row["mean"] == pytest.approx(mean)
    assert row["hi"] - row["mean"] == pytest.approx(stats.t.ppf(0.975, 2) * sem)
    assert row["p"] == pytest.approx(stats.ttest_rel(ours, theirs).pvalue)
    assert report["physvarmix/mpc"]["vs_physvarmix"] is None
    assert "physvarmix/no_mpc" in (tmp_path / "summary.md").read_text()
    assert "| physvarmix/mpc | 3 |" in capsys.readouterr().out


def test_bad_input_is_one_line(tmp_path):
    with pytest.raises(InputError, match="unknown variant 'nope': conf/ring_road/study.yaml has bc_perturb"):
        study.run(["nope"], [0], tmp_path)
    with pytest.raises(InputError, match="--seeds must look like 0-9 or 0,3,5"):
        study.parse_seeds("a-b")
    with pytest.raises(InputError, match="no study results under"):
        study.summary(tmp_path)
    assert set(study.variants()) >= {"physvarmix", "no_mpc", "top_mean_loss", "aux_mean_detached", "dt_0.1"}


def test_every_variant_but_dt_0_1_runs_on_the_studys_base_and_dt_0_1_is_the_configuration():
    """The stored rows were measured with the MPC step at 0.2 s; the ring road's default is now the table's 0.1 s."""
    base = "methods.physvarmix.module.mpc.dt=0.2"
    table = study.variants()
    assert table.pop("dt_0.1") == [] and all(overrides[0] == base for overrides in table.values())
    cfg = compose_config("ring_road/main", ["ring_road/method=[physvarmix]"])
    assert cfg.methods.physvarmix.module.mpc.dt == 0.1

"""The sample generator's command line: determinism and one-line errors for bad options."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest

from pipelines.sample.__main__ import main


def digest_tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


SMALL = ["--lyft-train-scenes", "2", "--lyft-validate-scenes", "1", "--nuplan-logs", "2",
         "--nuplan-scenes-per-log", "5", "--quiet"]


def test_same_seed_gives_byte_identical_files(tmp_path):
    for name in ("a", "b"):
        assert main([*SMALL, "--seed", "3", "--out", str(tmp_path / name)]) == 0
    a, b = digest_tree(tmp_path / "a"), digest_tree(tmp_path / "b")
    assert len(a) > 10 and a == b
    assert main([*SMALL, "--seed", "4", "--out", str(tmp_path / "c")]) == 0
    assert digest_tree(tmp_path / "c") != a


@pytest.mark.parametrize("args, message", [
    (["--lyft-train-scenes", "0"], "--lyft-train-scenes must be >= 1"),
    (["--nuplan-logs", "-2"], "--nuplan-logs must be >= 1"),
    (["--seed", "-1"], "--seed must be >= 0"),
    (["--lyft-validate-scenes", "-1"], "--lyft-validate-scenes must be >= 0"),
    (["--nuplan-scenes-per-log", "0"], "--nuplan-scenes-per-log must be >= 1"),
])
def test_bad_options_give_one_line_errors(args, message, capsys, tmp_path):
    assert main([*args, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
    assert not (tmp_path / "x").exists()


def test_out_that_is_a_file_is_rejected(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("not a folder")
    assert main(["--out", str(target)]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert target.read_text() == "not a folder"


def test_module_entry_point_reports_errors_without_traceback():
    proc = subprocess.run([sys.executable, "-m", "pipelines.sample", "--nuplan-logs", "0"],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.strip().startswith("error: ")

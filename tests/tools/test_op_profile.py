"""python -m pipelines.tools.op_profile on the small sample with the tiny model: both tables, the model's matmuls
among the operators and their input shapes, and the file; a step count below one is refused."""

from __future__ import annotations

import pytest
from train_helpers import SMALL_DATA, TINY_MODEL

from pipelines.tools import op_profile

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_operator_tables_of_training_steps(shards, tmp_path, capsys):
    out = tmp_path / "op_profile.txt"
    common = [f"paths.shards_dir={shards}", "size=sample_cpu", *SMALL_DATA, *TINY_MODEL]
    assert op_profile.main([*common, "--steps", "1", "--out", str(out)]) == 0
    text = out.read_text()
    by_op, by_shape = text.split("By operator and input shape:")
    assert text.startswith("1 training steps of ") and "1 thread(s)" in text.splitlines()[0]
    assert "aten::addmm" in by_op or "aten::mm" in by_op  # the linear layers ran under the profiler
    assert "AddmmBackward0" in text or "MmBackward0" in text  # and so did backward
    assert "[[" in by_shape  # the input shapes were recorded
    assert f"written: {out}" in capsys.readouterr().out


def test_zero_steps_is_refused():
    with pytest.raises(SystemExit) as err:
        op_profile.main(["--steps", "0"])
    assert err.value.code == 2

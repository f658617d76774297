"""The output fingerprint: what it leaves out (timings, sources' fingerprints) and what it catches (any other byte,
a file more or less), on hand-made files."""

from __future__ import annotations

import hashlib
import json

from pipelines.tools.fingerprint import compare, is_timing, shard_digests, without_keys


def test_timings_are_left_out_at_any_depth_and_nothing_else():
    report = {"cls_nr": 0.9, "scene_steps_per_s": 12.0, "simulator_share": 0.6,
              "references": {"log_replay": {"cls_nr": 1.0, "wall_s_total": 3.0}}, "rows": [{"time_s": 1, "id": 2}]}
    assert without_keys(report, is_timing) == {"cls_nr": 0.9, "references": {"log_replay": {"cls_nr": 1.0}},
                                       "rows": [{"id": 2}]}


def test_a_conversion_record_differing_only_in_its_source_fingerprint_digests_the_same(tmp_path):
    for name, stamp in (("a", "111:222"), ("b", "333:444")):
        (tmp_path / name / "_units").mkdir(parents=True)
        (tmp_path / name / "_units" / "u.json").write_text(json.dumps({"fingerprint": stamp, "parts": ["p0"]}))
        (tmp_path / name / "part.parquet").write_bytes(b"rows")
    a, b = shard_digests(tmp_path / "a"), shard_digests(tmp_path / "b")
    assert a == b
    assert a["part.parquet"] == hashlib.sha256(b"rows").hexdigest()
    (tmp_path / "b" / "_units" / "u.json").write_text(json.dumps({"fingerprint": "333:444", "parts": ["p1"]}))
    assert shard_digests(tmp_path / "b")["_units/u.json"] != a["_units/u.json"]


def test_compare_names_each_difference():
    a = {"sample": {"x": "1", "y": "2"}, "checkpoint": {"w": "3"}}
    b = {"sample": {"x": "1", "y": "9", "z": "4"}, "checkpoint": {}}
    assert compare(a, b) == ["checkpoint: w: only in A", "sample: y: differs", "sample: z: only in B"]
    assert compare(a, a) == []

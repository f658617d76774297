"""Checksummed shards (issue 26, items 2 and 3): every part's size and sha256 in the manifest, CRC32 page checksums
in the files; a damaged part is one line naming it wherever it is read, and a rerun of preprocessing converts it
again instead of skipping it."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
from preprocess_helpers import preprocess_config, tree_digest

from core.errors import InputError
from pipelines.closed_loop.scenes import load_scenes
from pipelines.preprocess.driver import run
from pipelines.preprocess.shard_reader import load_maps, part_names, read_checked, read_part


def lyft_config(shards: Path, out: Path, *extra: str):
    return preprocess_config("dataset=lyft", f"dataset.root={shards.parent / 'sample' / 'lyft'}", f"out_dir={out}",
                             *extra)


@pytest.fixture(scope="module")
def converted(shards, tmp_path_factory) -> Path:
    """The small sample's Lyft converted afresh (the session's shards stay untouched)."""
    out = tmp_path_factory.mktemp("integrity")
    assert run(lyft_config(shards, out)) == 0
    return out


def damaged_copy(converted: Path, tmp_path: Path) -> Path:
    out = tmp_path / "shards"
    shutil.copytree(converted, out)
    return out


def an_agents_part(out: Path) -> Path:
    split = out / "lyft" / "train"
    return split / "agents" / part_names(split)[0]


def test_the_manifest_records_every_part_as_written(converted):
    for split in ("train", "validate", "maps"):
        split_dir = converted / "lyft" / split
        manifest = json.loads((split_dir / "manifest.json").read_text())
        files = {str(p.relative_to(split_dir)): p for p in split_dir.glob("*/part-*.parquet")}
        assert set(manifest["digests"]) == set(files) and files
        for key, path in files.items():
            data = path.read_bytes()
            assert manifest["digests"][key] == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def test_page_checksums_catch_an_overwrite_without_the_manifest(converted, tmp_path):
    """Without the manifest's digests (an old manifest), the pages' CRC32 still catches 200 overwritten bytes
    anywhere in the data pages (the file's middle third here), each as one line naming the part."""
    out = damaged_copy(converted, tmp_path)
    part = an_agents_part(out)
    original = part.read_bytes()
    for k in range(8):
        offset = len(original) // 3 + k * (len(original) // 24)
        part.write_bytes(original[:offset] + bytes(200) + original[offset + 200:])
        with pytest.raises(InputError, match=f"{part}: not a readable Parquet part") as err:
            read_checked(part.parent.parent, "agents", part.name, {})
        assert "\n" not in str(err.value)


@pytest.mark.parametrize("damage, message", [
    (lambda data: data[: len(data) // 2], "bytes where the manifest records"),
    (lambda data: data[:1000] + bytes(200) + data[1200:], "its sha256 is not the manifest's"),
])
def test_every_reader_names_the_damaged_part(converted, tmp_path, damage, message):
    out = damaged_copy(converted, tmp_path)
    part = an_agents_part(out)
    part.write_bytes(damage(part.read_bytes()))
    split = part.parent.parent
    maps = load_maps(out / "lyft", 20, 13)
    with pytest.raises(InputError, match=f"{part}: .*{message}"):
        list(read_part(split, part.name, maps))
    with pytest.raises(InputError, match=f"{part}: .*{message}"):  # the closed loop's reader (evaluate.py)
        load_scenes(split, 20, 13, 10, 20)
    lanes = next((out / "lyft" / "maps" / "lanes").glob("part-*.parquet"))
    lanes.write_bytes(lanes.read_bytes()[:100])
    with pytest.raises(InputError, match=f"{lanes}: 100 bytes where the manifest records"):
        load_maps(out / "lyft", 20, 13)


def test_a_rerun_repairs_a_truncated_part_and_verify_a_same_size_overwrite(shards, converted, tmp_path):
    out = damaged_copy(converted, tmp_path)
    before = tree_digest(out / "lyft")
    part = an_agents_part(out)
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    assert run(lyft_config(shards, out)) == 0  # the size differs from the record: converted again
    assert tree_digest(out / "lyft") == before
    part.write_bytes(data[:1000] + bytes(200) + data[1200:])  # same size: only the digest can tell
    assert run(lyft_config(shards, out)) == 0
    assert part.read_bytes() != data  # a plain rerun checks sizes only
    assert run(lyft_config(shards, out, "verify=true")) == 0
    assert tree_digest(out / "lyft") == before


def test_records_without_digests_are_converted_again(shards, converted, tmp_path):
    """Shards converted before parts carried digests: a rerun does not trust their records."""
    out = damaged_copy(converted, tmp_path)
    before = tree_digest(out / "lyft")
    records = list((out / "lyft" / "_units").rglob("*.json"))
    assert records
    for record in records:
        data = json.loads(record.read_text())
        data.pop("digests")
        record.write_text(json.dumps(data))
    part = an_agents_part(out)
    part.write_bytes(part.read_bytes()[:100])
    assert run(lyft_config(shards, out)) == 0
    assert tree_digest(out / "lyft") == before

"""The preprocessing driver: convert a release into Parquet shards, resumably, on 1..N workers/machines.

The driver is dataset-agnostic: a dataset adapter plans *units* (pipelines/preprocess/units.py) and reads them into
scene records; this module partitions units over shards and workers, writes every unit's part files
atomically with a completion record, skips units already recorded (resume), and rebuilds each split's
``manifest.json`` from the records, so the output is the same whatever the number of workers or shards.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from functools import lru_cache
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from core.atomic import remove_path, write_text_atomic
from core.errors import InputError
from pipelines.datasets.adapter import MAP_SPLIT, DatasetAdapter, Unit, make_adapter, quick_fingerprint
from pipelines.preprocess.shards import (
    MAP_TABLES,
    SCENE_TABLES,
    SCHEMA_VERSION,
    map_tables,
    scene_tables,
    write_parquet,
)
from pipelines.preprocess.units import (
    MAX_DANGLING_FRACTION,
    UnitResult,
    content_hash,
    map_integrity,
    missing_route_warning,
    part_digest,
    too_dangling,
)
from pipelines.setting_checks import check_preprocess_settings

log = logging.getLogger("preprocess")


class ConversionError(InputError):
    """An expected bad-input problem under ``on_error=raise``: reported as one line, no traceback."""


# a plain name: no path separator, not '.', '..' or hidden, not empty; '_' starts the driver's own entries
_PLAIN_NAME = re.compile(r"[^/\\\x00._][^/\\\x00]*")


def check_name(setting: str, value) -> None:
    """A config value used as one path component under ``out_dir`` must be a plain name, not a path."""
    if not (isinstance(value, str) and _PLAIN_NAME.fullmatch(value)):
        raise InputError(f"{setting}: {value!r} is not a plain name (a name, not a path: no '/' or '\\', "
                         "not empty, not starting with '.' or '_')")


def check_names(dataset_cfg: dict) -> None:
    """The dataset name and its split names (folders of ``<out_dir>/<dataset>/``), before anything is written."""
    check_name("dataset.name", dataset_cfg.get("name"))
    splits = dataset_cfg.get("splits")
    if not isinstance(splits, list) or not splits:
        raise InputError(f"dataset.splits: expected a non-empty list of split names, got {splits!r}")
    for split in splits:
        check_name("dataset.splits", split)
        if split == MAP_SPLIT:
            raise InputError(f"dataset.splits: '{MAP_SPLIT}' is reserved for the maps (<out_dir>/<dataset>/maps)")


def tables_of(split: str) -> tuple[str, ...]:
    return MAP_TABLES if split == MAP_SPLIT else SCENE_TABLES


def part_file(key: str) -> str:
    """The file name of a unit's part in each of its split's tables (listed in the manifest's ``parts``)."""
    return f"part-{key}.parquet"


# Which splits are converted and which of them training reads: a unit's content does not depend on them, so adding
# a split (the benchmark's test) keeps the units of the others.
SPLIT_SELECTION_KEYS = ("splits", "train_split", "val_split", "test_split", "log_splits")


def config_hash(dataset_cfg: dict, features: dict) -> str:
    """What the shard contents depend on (not workers, shards or paths of the output, nor the split selection)."""
    content = {k: v for k, v in dataset_cfg.items() if k not in SPLIT_SELECTION_KEYS}
    text = json.dumps({"dataset": content, "features": features, "schema": SCHEMA_VERSION}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def part_path(out: Path, unit: Unit, table: str) -> Path:
    return out / unit.split / table / part_file(unit.key)


def record_path(out: Path, key: str) -> Path:
    return out / "_units" / f"{key}.json"


@lru_cache(maxsize=1)
def _dataset_in_worker(cfg_json: str, features_json: str) -> DatasetAdapter:
    return make_adapter(json.loads(cfg_json), json.loads(features_json))


def convert_unit(unit: Unit, cfg_json: str, features_json: str, out: str, fingerprint: str) -> UnitResult:
    """Convert one unit and write its parts and its completion record (runs in a worker process)."""
    dataset = _dataset_in_worker(cfg_json, features_json)
    out_dir = Path(out)
    result = UnitResult(unit.key, unit.split, fingerprint=fingerprint)
    try:
        if unit.split == MAP_SPLIT:
            record = dataset.load_map(unit.params[0])
            tables = map_tables(record)
            if "references" in record.meta:  # not for a missing map converted empty (allow_missing_map)
                result.integrity = map_integrity(unit.source, record.meta["references"])
            result.warnings = list(record.meta.get("warnings", []))
        else:
            records, result.skipped = dataset.read_unit(unit)
            tables = scene_tables(records, dataset.load_map(records[0].map_id)) if records else {}
            result.frames = sum(r.num_frames for r in records)
            result.warnings = missing_route_warning(unit.source, records)
    except ValueError as err:  # a source-level problem: the whole unit is skipped with its reason
        result.skipped = [(unit.source, str(err))]
        tables = {}
    for name in tables_of(unit.split):
        if name in tables:
            write_parquet(tables[name], part_path(out_dir, unit, name))
            result.rows[name] = tables[name].num_rows
            result.digests[name] = part_digest(part_path(out_dir, unit, name))
        else:  # nothing converted this time: a part left by an earlier conversion of the unit must go
            remove_path(part_path(out_dir, unit, name))
    path = record_path(out_dir, unit.key)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, result.to_json())
    return result


def _done(out: Path, unit: Unit, fingerprint: str, verify: bool) -> UnitResult | None:
    """The unit's record if its parts are still what it converted (else None: convert it again). Sizes are
    always checked against the record's digests, the sha256 too with ``verify``; a record without digests
    (written before parts carried them) is never trusted, so a truncated or overwritten part is repaired."""
    path = record_path(out, unit.key)
    if not path.is_file():
        return None
    result = UnitResult.from_json(path.read_text())
    if result.fingerprint != fingerprint:
        return None  # a changed source or configuration
    for table in result.rows:
        part, expected = part_path(out, unit, table), result.digests.get(table)
        if expected is None or not part.is_file():
            return None
        if part.stat().st_size != expected["size"] or (verify and part_digest(part) != expected):
            log.warning("%s: not the part its conversion wrote (size or sha256 differs): converting it again", part)
            return None
    return result


def run(cfg: DictConfig) -> int:
    """Convert this shard's units; returns the process exit status."""
    dataset_cfg = OmegaConf.to_container(cfg.dataset, resolve=True)
    features = OmegaConf.to_container(cfg.features, resolve=True)
    raise_on_error = cfg.on_error == "raise"
    check_preprocess_settings(cfg, features)
    if cfg.on_error not in ("skip", "raise"):
        raise InputError(f"on_error must be skip or raise, got {cfg.on_error}")
    if not (0 <= cfg.shard_index < cfg.num_shards):
        raise InputError(f"shard_index {cfg.shard_index} outside [0, num_shards={cfg.num_shards})")
    check_names(dataset_cfg)
    dataset: DatasetAdapter = make_adapter(dataset_cfg, features)
    out = Path(cfg.out_dir) / dataset.name
    units, problems = dataset.plan()
    for unit in units:
        check_name(f"the unit of {unit.source}", unit.key)
    failures = [p for p in problems if p[0] != MAP_SPLIT]  # MAP_SPLIT entries are notes (allow_missing_map)
    if failures and raise_on_error:
        raise ConversionError(failures[0][2])
    writable_out_dir(out, cfg.out_dir)
    chash = config_hash(dataset_cfg, features)
    mine = [u for i, u in enumerate(units) if i % cfg.num_shards == cfg.shard_index]
    results = {}
    pending = []
    for unit in mine:
        fingerprint = f"{unit.fingerprint}:{chash}"
        done = _done(out, unit, fingerprint, bool(cfg.get("verify", False)))
        if done is None:
            pending.append((unit, fingerprint))
        else:
            results[unit.key] = done
            _check_map(done, raise_on_error)  # said on every run, and a rerun under raise fails again
    log.info("%s: %d units in this shard, %d already converted, %d to do", dataset.name, len(mine),
             len(results), len(pending))
    _run_pending(pending, dataset_cfg, features, out, cfg, results, raise_on_error)
    lost = write_manifests(out, dataset, units, problems, dataset_cfg, features)
    status = _summarise(dataset.name, results, problems, out)
    if lost:
        raise InputError("; ".join(f"split '{split}' lost, nothing of it converted ({reason}): see "
                                   f"{out / split / 'manifest.json'}" for split, reason in lost.items()))
    return status


def writable_out_dir(out: Path, setting: str) -> None:
    """Create ``out`` and check a file can be written in it, so a read-only or impossible out_dir is one line."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as err:
        raise InputError(f"out_dir={setting}: cannot write under {out} "
                         f"({err.strerror or type(err).__name__})") from None


def _run_pending(pending, dataset_cfg, features, out, cfg, results, raise_on_error) -> None:
    args = (json.dumps(dataset_cfg, sort_keys=True), json.dumps(features, sort_keys=True), str(out))
    start, frames = time.perf_counter(), 0
    bar = tqdm(total=len(pending), desc=f"{dataset_cfg['name']} units", unit="unit", disable=not cfg.progress)

    def collect(result: UnitResult) -> None:
        nonlocal frames
        results[result.key] = result
        frames += result.frames
        bar.set_postfix(frames=frames, frames_per_s=f"{frames / max(time.perf_counter() - start, 1e-9):.0f}")
        bar.update()
        if result.skipped and raise_on_error:
            raise ConversionError(result.skipped[0][1])
        for warning in result.warnings:  # once, when the unit converts; the manifest keeps them
            tqdm.write(f"warning: {warning}", file=sys.stderr)
        _check_map(result, raise_on_error)

    try:
        if cfg.num_workers <= 1:
            for unit, fingerprint in pending:
                collect(convert_unit(unit, *args, fingerprint))
        else:
            with ProcessPoolExecutor(max_workers=cfg.num_workers) as pool:
                futures = [pool.submit(convert_unit, unit, *args, fp) for unit, fp in pending]
                try:
                    for future in as_completed(futures):
                        collect(future.result())
                except ConversionError:
                    for f in futures:
                        f.cancel()
                    raise
    finally:
        bar.close()


def _check_map(result: UnitResult, raise_on_error: bool) -> None:
    """A map whose references name missing elements: one warning line on stderr (the manifest records the counts),
    or under raise, when more than ``MAX_DANGLING_FRACTION`` of them dangle, one error line naming the file."""
    warning = result.integrity.get("warning")
    if warning is None:
        return
    if raise_on_error and too_dangling(result.integrity):
        raise ConversionError(f"{warning} Stopped: on_error=raise refuses a map without references or with over "
                              f"{MAX_DANGLING_FRACTION:.0%} of them dangling (skip converts it with this warning)")
    tqdm.write(f"warning: {warning}", file=sys.stderr)


def _source_hashes(out: Path, paths: list[Path]) -> list[dict]:
    """Content hashes of the sources, cached by quick fingerprint so reruns do not re-read terabytes."""
    cache_path = out / "_sources.json"
    cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}
    entries = []
    for p in paths:
        fp = quick_fingerprint(p)
        hit = cache.get(str(p))
        if hit is None or hit.get("fingerprint") != fp:
            hit = {**content_hash(p), "fingerprint": fp}
            cache[str(p)] = hit
        entries.append({k: hit[k] for k in ("path", "size", "sha256")})
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(cache_path, json.dumps(cache, sort_keys=True, indent=1))
    return entries


def write_manifests(out: Path, dataset: DatasetAdapter, units: list[Unit], problems, dataset_cfg: dict,
                    features: dict) -> dict[str, str]:
    """One manifest per split (and one for the maps), from every completion record present; removes the part
    files the manifest does not list. Returns {split: reason} for the lost splits (docs/failure-modes.md)."""
    chash = config_hash(dataset_cfg, features)
    lost = {}
    for split in sorted({u.split for u in units} | set(dataset_cfg.get("splits", []))):
        planned = [u for u in units if u.split == split]
        recorded = {u.key: UnitResult.from_json(record_path(out, u.key).read_text())
                    for u in planned if record_path(out, u.key).is_file()}
        records = list(recorded.values())
        skipped = sorted([list(s) for r in records for s in r.skipped]
                         + [[source, reason] for where, source, reason in problems if where == split])
        frames = sum(r.frames for r in records)
        if split != MAP_SPLIT and len(records) == len(planned) and frames == 0:
            lost[split] = (skipped[0][1] if skipped else "no input planned" if not planned else "no frames")
        parts = sorted(part_file(r.key) for r in records if r.rows)
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "dataset": dataset.name,
            "split": split,
            "config": {"dataset": dataset_cfg, "features": features},
            "sources": _source_hashes(out, dataset.sources(split)),
            "units": {"planned": len(planned), "converted": len(records)},
            "complete": len(records) == len(planned) and split not in lost,
            "lost": lost.get(split),
            "frames": frames,
            "rows": {t: sum(r.rows.get(t, 0) for r in records) for t in tables_of(split)},
            "parts": parts,
            "digests": {f"{table}/{part_file(r.key)}": digest for r in records for table, digest in r.digests.items()},
            "skipped": skipped,
            "warnings": sorted(w for r in records for w in r.warnings),
        }
        if split == MAP_SPLIT:  # per map unit: its references, those naming no element, the warning (units.py)
            manifest["integrity"] = {r.key: r.integrity for r in records if r.integrity}
        # a unit whose record is current is not being converted anywhere: its unlisted parts can go too
        in_progress = {part_file(u.key) for u in planned
                       if u.key not in recorded or recorded[u.key].fingerprint != f"{u.fingerprint}:{chash}"}
        _remove_unlisted_parts(out / split, tables_of(split), set(parts) | in_progress)
        (out / split).mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / split / "manifest.json", json.dumps(manifest, sort_keys=True, indent=1))
    return lost


def _remove_unlisted_parts(split_dir: Path, tables: tuple[str, ...], keep: set[str]) -> None:
    """Part files of units no longer planned (a source removed or unusable) or that converted nothing: what
    lies on disk is what the manifest lists (and, while other shards run, the parts they are writing)."""
    for table in tables:
        for path in (split_dir / table).glob("part-*.parquet"):
            if path.name not in keep:
                log.info("removing %s: not in the manifest", path)
                path.unlink()


def _summarise(name: str, results: dict[str, UnitResult], problems, out: Path) -> int:
    frames = sum(r.frames for r in results.values())
    skipped = [s for r in results.values() for s in r.skipped] + [(src, why) for _, src, why in problems]
    print(f"{name}: {frames} frames in {out}; {len(skipped)} inputs skipped")
    for what, reason in skipped[:20]:
        print(f"  skipped {what}: {reason}")
    if len(skipped) > 20:
        print(f"  ... and {len(skipped) - 20} more (see the manifests)")
    return 0 if frames > 0 else 1

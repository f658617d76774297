"""``python -m pipelines.tools.fingerprint OUT.json`` / ``... --compare A.json B.json``: a digest of everything the
platform writes on the sample, so a pure move or rename can be shown to change no output.

Run it in a fresh clone (it writes the repository's ``data/`` and ``outputs/fingerprint/``) before and after a
change and compare the two files. What it digests, each by sha256:

- every file of the generated sample (``data/sample``) and of its shards (``data/shards``), manifests included;
- the tensors of a 3-step ``sample_cpu`` checkpoint (the state dict, not the pickled file, which holds paths);
- a Lyft closed-loop evaluation of that checkpoint and a nuPlan constant-velocity one (3 scenes each):
  ``report.json`` without its timings, ``per_scene.csv``, ``per_scene_references.csv``, the rollouts;
- a short ring-road run's results.

Left out: timings (and ``simulator_share``, a ratio of two), and the conversion records' ``fingerprint`` (a
source's sizes and modification times, which a regenerated sample changes); everything else must match byte for
byte. ``--digest-only`` digests the outputs already there.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import torch

WORK = Path("outputs/fingerprint")
TIMING_WORDS = ("per_s", "seconds", "_s_", "wall", "time", "elapsed", "simulator_share")
CKPT = WORK / "train" / "checkpoints" / "last.ckpt"
QUIET = ["render.figures=0", "render.animations=0", "wandb.enabled=false"]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tree_digests(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root``, keyed by its path relative to it."""
    return {str(p.relative_to(root)): sha256(p) for p in sorted(root.rglob("*")) if p.is_file()}


def without_keys(value, drop: Callable[[str], bool]):
    """``value`` (parsed JSON) without the keys ``drop`` is true of, at any depth."""
    if isinstance(value, dict):
        return {k: without_keys(v, drop) for k, v in value.items() if not drop(k)}
    if isinstance(value, list):
        return [without_keys(v, drop) for v in value]
    return value


def is_timing(key: str) -> bool:
    """A key that names a duration or a rate (or ``simulator_share``, a ratio of two)."""
    return any(w in key for w in TIMING_WORDS)


def json_digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()


def shard_digests(root: Path) -> dict[str, str]:
    """``tree_digests`` of the shards, the conversion records (``_units/``, ``_sources.json``) without the
    sources' fingerprints."""
    out = tree_digests(root)
    for name in out:
        if "_units/" in name or name.endswith("_sources.json"):
            out[name] = json_digest(without_keys(json.loads((root / name).read_text()), "fingerprint".__eq__))
    return out


def evaluation_digests(run: Path) -> dict[str, str]:
    report = without_keys(json.loads((run / "report.json").read_text()), is_timing)
    out = {"report.json (no timings)": json_digest(report)}
    for name in ("per_scene.csv", "per_scene_references.csv"):
        out[name] = sha256(run / name)
    out.update({f"rollouts/{k}": v for k, v in tree_digests(run / "rollouts").items()})
    return out


def checkpoint_digests(ckpt: Path) -> dict[str, str]:
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    return {name: hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest() for name, t in sorted(state.items())}


def run(*args: str) -> None:
    print("+", " ".join(args), flush=True)
    subprocess.run([sys.executable, *args], check=True)


def run_all() -> None:
    """Everything the digests cover, made again from nothing: sample, shards, a 3-step run, two evaluations and
    a short ring-road run."""
    shutil.rmtree(WORK, ignore_errors=True)
    for folder in ("data/sample", "data/shards"):
        shutil.rmtree(folder, ignore_errors=True)
    run("-m", "pipelines.sample", "--quiet")
    run("-m", "pipelines.preprocess", "progress=false")
    run("train.py", "experiment=sample_cpu", "dataset=lyft", "trainer.max_steps=3", "logger=csv",
        f"hydra.run.dir={WORK / 'train'}")
    run("evaluate.py", f"ckpt={CKPT}", "dataset=lyft", "num_scenes=3", *QUIET, f"hydra.run.dir={WORK / 'eval_lyft'}")
    run("evaluate.py", "policy=constant_velocity", "dataset=nuplan", "num_scenes=3", *QUIET,
        f"hydra.run.dir={WORK / 'eval_nuplan'}")
    run("-m", "pipelines.ring_road", "trainer.max_steps=20", "evaluation.repetitions=3",
        f"hydra.run.dir={WORK / 'ring_road'}")


def digests() -> dict[str, dict[str, str]]:
    ring = WORK / "ring_road"
    ring_results = {str(p.relative_to(ring)): json_digest(without_keys(json.loads(p.read_text()), is_timing))
                    for p in sorted(ring.glob("*.json"))}
    ring_results.update({str(p.relative_to(ring)): sha256(p) for p in sorted(ring.glob("*.parquet"))})
    return {"sample": tree_digests(Path("data/sample")), "shards": shard_digests(Path("data/shards")),
            "checkpoint": checkpoint_digests(CKPT), "evaluate_lyft": evaluation_digests(WORK / "eval_lyft"),
            "evaluate_nuplan": evaluation_digests(WORK / "eval_nuplan"), "ring_road": ring_results}


def compare(a: dict, b: dict) -> list[str]:
    """One line per part and file that differs, is missing or is new."""
    lines = []
    for part in sorted(set(a) | set(b)):
        pa, pb = a.get(part, {}), b.get(part, {})
        for name in sorted(set(pa) | set(pb)):
            if pa.get(name) != pb.get(name):
                state = "only in A" if name not in pb else "only in B" if name not in pa else "differs"
                lines.append(f"{part}: {name}: {state}")
        print(f"{part}: {len(pa)} digests in A, {len(pb)} in B, "
              f"{sum(1 for n in pa if pa.get(n) == pb.get(n))} equal")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", type=Path, help="where to write the digests (JSON)")
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"), help="compare two digest files")
    parser.add_argument("--digest-only", action="store_true", help="digest the outputs already there")
    args = parser.parse_args(argv)
    if args.compare:
        differences = compare(*(json.loads(p.read_text()) for p in args.compare))
        print("\n".join(differences) or "identical")
        return 1 if differences else 0
    if args.out is None:
        parser.error("give OUT.json or --compare A B")
    if not args.digest_only:
        run_all()
    found = digests()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(found, indent=1, sort_keys=True))
    print(f"{sum(len(v) for v in found.values())} digests -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``python -m pipelines.ring_road.study``: the ring road's MPC question over training seeds (issue 23, item 1).

Each variant of ``conf/ring_road/study.yaml`` trains PhysVarMix with its overrides, once per seed, and drives the
trained model twice: with its MPC on and off (the 2 x 2 of trained / evaluated with the MPC comes from the
``physvarmix`` and ``no_mpc`` variants). BC-perturb is trained per seed as the reference. Every (variant, seed)
is one JSON file under ``--out``, written when complete, so a rerun resumes; ``--summary`` (also run at the end)
pairs the variants by seed and writes ``summary.md`` and ``summary.json``: per row the mean over seeds of the
mean |r - 50| with its Student-t 95 % interval, and paired differences against the study's base (PhysVarMix
with the MPC step of 0.2 s, the ring road's until 2026-12-22; ``dt_0.1`` is the configuration as it is now) and
against BC-perturb, with their intervals and t-test p-values.

    python -m pipelines.ring_road.study --seeds 0-9 --variants physvarmix,no_mpc
    python -m pipelines.ring_road.study --summary
    python -m pipelines.ring_road.study --seeds 0-1 trainer.max_steps=50   # any overrides, for every run
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tqdm import tqdm

from core.atomic import write_text_atomic
from core.config import CONF_DIR, compose_config
from core.errors import InputError, one_line_errors
from pipelines.ring_road.evaluation import radius_errors, summarize
from pipelines.ring_road.methods import evaluate, train
from pipelines.statistics import t_interval

OUT = Path("outputs/ring_road_study")
REFERENCE = "bc_perturb"
BASELINE = ("physvarmix", "mpc")  # the row every other is paired against: the study's base (dt 0.2), with its MPC


def variants() -> dict[str, list[str]]:
    """Variant name -> overrides of conf/ring_road/main.yaml for the physvarmix method."""
    study = OmegaConf.load(CONF_DIR / "ring_road" / "study.yaml")
    table = OmegaConf.to_container(study, resolve=True)["variants"]
    return {name: list(overrides) for name, overrides in table.items()}



def parse_seeds(text: str) -> list[int]:
    """'0-9' or '0,3,5' -> seeds."""
    try:
        if "-" in text:
            first, last = (int(v) for v in text.split("-"))
            return list(range(first, last + 1))
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--seeds must look like 0-9 or 0,3,5, got {text!r}") from None


def drive(module, cfg, carry_state: bool = False) -> dict[str, dict[str, float]]:
    """Mean over the 100 rollouts of each error metric."""
    errors = radius_errors(evaluate(module, cfg, carry_state), cfg.evaluation.radius, cfg.evaluation.threshold)
    return {name: stats["mean"] for name, stats in summarize(errors).items()}


def run_one(variant: str, overrides: list[str], seed: int) -> dict:
    """Train one (variant, seed) and drive it; PhysVarMix with its MPC on, on with its end state carried from step
    to step (``mpc_carried``) and off, BC-perturb once."""
    method = REFERENCE if variant == REFERENCE else "physvarmix"
    cfg = compose_config("ring_road/main", [f"ring_road/method=[{method}]", f"seed={seed}", *overrides])
    torch.set_num_threads(cfg.threads)
    tic = time.perf_counter()
    with tempfile.TemporaryDirectory() as logs:
        module = train(method, cfg.methods[method], cfg, Path(logs))
    result = {"variant": variant, "seed": seed, "overrides": overrides, "train_seconds": time.perf_counter() - tic}
    if method == REFERENCE:
        result["driven"] = {"direct": drive(module, cfg)}
        return result
    result["driven"] = {}
    for mode, enabled, carried in (("mpc", True, False), ("mpc_carried", True, True), ("no_mpc", False, False)):
        module.mpc_enabled = enabled
        result["driven"][mode] = drive(module, cfg, carried)
    return result


def result_path(out: Path, variant: str, seed: int) -> Path:
    return out / variant / f"seed_{seed}.json"


def run(names: list[str], seeds: list[int], out: Path, common: list[str] = ()) -> None:
    """Every (variant, seed) not yet under ``out``; ``common``: overrides added to every run's."""
    table = {REFERENCE: [], **variants()}
    unknown = [n for n in names if n not in table]
    if unknown:
        raise InputError(f"unknown variant {unknown[0]!r}: conf/ring_road/study.yaml has {', '.join(table)}")
    # seed-major: every variant of the first seeds is done before the later seeds start
    todo = [(n, s) for s in seeds for n in names if not result_path(out, n, s).is_file()]
    for name, seed in tqdm(todo, desc="ring-road study", unit="run"):
        result = run_one(name, [*table[name], *common], seed)
        path = result_path(out, name, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(result, indent=1))
        tqdm.write(f"{name} seed {seed}: " + ", ".join(f"{mode} {r['mean_abs_error']:.3f} m"
                                                      for mode, r in result["driven"].items()))


def load(out: Path) -> dict[tuple[str, str], dict[int, dict]]:
    """(variant, driven mode) -> seed -> metrics, from every result file under ``out``."""
    rows: dict[tuple[str, str], dict[int, dict]] = {}
    for path in sorted(out.glob("*/seed_*.json")):
        result = json.loads(path.read_text())
        for mode, metrics in result["driven"].items():
            rows.setdefault((result["variant"], mode), {})[result["seed"]] = metrics
    return rows


def paired(a: dict[int, dict], b: dict[int, dict], key: str) -> dict:
    seeds = sorted(set(a) & set(b))
    mean, lo, hi, p = t_interval([a[s][key] - b[s][key] for s in seeds])
    return {"seeds": len(seeds), "mean": mean, "lo": lo, "hi": hi, "p": p}


def summary(out: Path, key: str = "mean_abs_error") -> dict:
    """Per row: the seeds' values, their mean and interval, and the differences paired by seed."""
    rows = load(out)
    if not rows:
        raise InputError(f"no study results under {out}: run python -m pipelines.ring_road.study first")
    reference = rows.get((REFERENCE, "direct"), {})
    baseline = rows.get(BASELINE, {})
    report = {}
    for (variant, mode), by_seed in sorted(rows.items()):
        mean, lo, hi, _ = t_interval([m[key] for m in by_seed.values()])
        report[f"{variant}/{mode}"] = {
            "seeds": sorted(by_seed), "values": [by_seed[s][key] for s in sorted(by_seed)],
            "mean": mean, "lo": lo, "hi": hi,
            "max_abs_error_mean": sum(m["max_abs_error"] for m in by_seed.values()) / len(by_seed),
            "vs_physvarmix": paired(by_seed, baseline, key) if (variant, mode) != BASELINE else None,
            "vs_bc_perturb": paired(by_seed, reference, key) if variant != REFERENCE else None,
        }
    write_text_atomic(out / "summary.json", json.dumps(report, indent=1))
    write_text_atomic(out / "summary.md", markdown(report))
    return report


def _diff(d: dict | None) -> str:
    if not d or d["seeds"] < 2:
        return ""
    return f"{d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] p={d['p']:.3g}"


def markdown(report: dict) -> str:
    lines = ["| variant / driven | seeds | mean abs(r - 50) m, mean [95 % t over seeds] | mean max m | "
             "minus PhysVarMix (paired by seed) | minus BC-perturb (paired by seed) |", "|---|---:|---|---:|---|---|"]
    for name, r in report.items():
        lines.append(f"| {name} | {len(r['seeds'])} | {r['mean']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}] | "
                     f"{r['max_abs_error_mean']:.2f} | {_diff(r['vs_physvarmix'])} | {_diff(r['vs_bc_perturb'])} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-9")
    parser.add_argument("--variants", default=",".join([REFERENCE, *variants()]),
                        help="comma-separated names of conf/ring_road/study.yaml, and bc_perturb")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--summary", action="store_true", help="only summarise the results under --out")
    parser.add_argument("overrides", nargs="*", help="conf/ring_road/main.yaml overrides for every run")
    args = parser.parse_args(argv)
    with one_line_errors():
        if not args.summary:
            run(args.variants.split(","), parse_seeds(args.seeds), args.out, args.overrides)
        print(markdown(summary(args.out)), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())

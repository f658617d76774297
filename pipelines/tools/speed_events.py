"""``python -m pipelines.tools.speed_events EVAL_RUN[=LABEL] ... [--out DIR]``: does the simulated ego stop where
the logged one stops, and start where it starts (issue 23 item 4: Lyft's remaining failures are speed)?

From the ``rollouts/`` of closed-loop ``evaluate.py`` run folders (``pipelines.tools.drift``'s traces: both speeds
by backward differences, smoothed here over ``SMOOTH_S``), every logged speed event of a scene:

- a **stop**: the logged ego, after moving at ``MOVING_MPS`` or more, is at ``STOPPED_MPS`` or less for at least
  ``HOLD_S``; it is *followed* when the simulated ego is at ``FOLLOW_STOPPED_MPS`` or less at some time from
  ``BEFORE_S`` before to ``AFTER_S`` after the logged stop began;
- a **start**: the logged ego, after standing (``STOPPED_MPS``, ``HOLD_S``), reaches ``MOVING_MPS``; the start is
  its last standing frame, and it is *followed* when the simulated ego reaches ``FOLLOW_MOVING_MPS`` from
  ``BEFORE_S`` before to ``AFTER_S`` after it.

Each event also says whether the simulated ego had already left the off-road corridor before it (then its
speed answers another situation than the log's) and its speed ``BEFORE_S`` before it. Only events the simulated
ego meets in the log's situation test it: a stop met moving (at ``FOLLOW_MOVING_MPS`` or more; an ego already
standing "follows" every stop) and a start met standing (at ``FOLLOW_STOPPED_MPS`` or less at the logged start;
an ego already moving "follows" every start), both inside the corridor. Writes ``speed_events.csv`` (one row per
event) into ``--out`` and prints per run the events so met and followed, with a Wilson 95 % interval.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from core.atomic import write_text_atomic
from core.errors import one_line_errors
from pipelines.statistics import wilson_interval
from pipelines.tools.drift import read_rollouts, scene_trace
from pipelines.tools.run_labels import labelled_runs

MOVING_MPS, STOPPED_MPS, HOLD_S, SMOOTH_S = 3.0, 0.5, 1.0, 0.5
FOLLOW_STOPPED_MPS, FOLLOW_MOVING_MPS = 1.0, 2.0
BEFORE_S, AFTER_S = 2.0, 3.0
CORRIDOR_M = 2.0  # the off-road metric's lateral corridor (docs/evaluation.md)


def smoothed(speed: np.ndarray, time_s: np.ndarray) -> np.ndarray:
    """A centred rolling mean over ``SMOOTH_S`` (the backward differences of 10 Hz poses are noisy)."""
    frames = max(1, round(SMOOTH_S / float(np.nanmedian(np.diff(time_s)))))
    return pd.Series(speed).rolling(frames, center=True, min_periods=1).mean().to_numpy()


def held(mask: np.ndarray, start: int, time_s: np.ndarray) -> bool:
    """Whether ``mask`` stays true from frame ``start`` for at least ``HOLD_S``."""
    end = start
    while end + 1 < len(mask) and mask[end + 1]:
        end += 1
    return time_s[end] - time_s[start] >= HOLD_S - 1e-9


def logged_events(time_s: np.ndarray, log: np.ndarray) -> list[tuple[str, int]]:
    """(kind, frame) of every logged stop (its first standing frame) and start (its last standing frame, where
    the logged ego begins to move), in time order."""
    events, moved, stood = [], False, False
    for i in range(1, len(log)):
        if log[i] >= MOVING_MPS:
            if stood:
                events.append(("start", int(np.flatnonzero(log[:i] <= STOPPED_MPS)[-1])))
                stood = False
            moved = True
        elif log[i] <= STOPPED_MPS and log[i - 1] > STOPPED_MPS and held(log <= STOPPED_MPS, i, time_s):
            if moved:
                events.append(("stop", i))
            moved, stood = False, True
        elif i == 1 and log[0] <= STOPPED_MPS and held(log <= STOPPED_MPS, 0, time_s):
            stood = True  # standing at the scene's start
    return events


def scene_events(trace: pd.DataFrame) -> list[dict]:
    """The logged speed events of one scene's trace and whether the simulated ego followed each."""
    time_s = trace["time_s"].to_numpy()
    log = smoothed(trace["log_speed_mps"].to_numpy(), time_s)
    sim = smoothed(trace["sim_speed_mps"].to_numpy(), time_s)
    deviation = trace["deviation_m"].to_numpy()
    out = []
    for kind, frame in logged_events(time_s, log):
        t = time_s[frame]
        if kind == "stop":
            window = (time_s >= t - BEFORE_S) & (time_s <= t + AFTER_S)
            followed = bool(np.nanmin(sim[window]) <= FOLLOW_STOPPED_MPS)
        else:
            window = (time_s >= t - BEFORE_S) & (time_s <= t + AFTER_S)
            followed = bool(np.nanmax(sim[window]) >= FOLLOW_MOVING_MPS)
        before = sim[max(0, int(np.searchsorted(time_s, t - BEFORE_S)))]
        met = before >= FOLLOW_MOVING_MPS if kind == "stop" else sim[frame] <= FOLLOW_STOPPED_MPS
        inside = not bool((deviation[:frame + 1] > CORRIDOR_M).any())
        out.append({"kind": kind, "time_s": float(t - time_s[0]), "sim_speed_before_mps": float(before),
                    "sim_speed_at_mps": float(sim[frame]), "followed": followed, "inside_corridor": inside,
                    "met": bool(met and inside)})
    return out


def speed_events(runs: dict[str, Path]) -> pd.DataFrame:
    """One row per (run, scene, seed, logged event)."""
    rows = []
    for label, run_dir in runs.items():
        for (scene_id, seed), frames in read_rollouts(run_dir).groupby(["scene_id", "seed"], sort=True):
            for event in scene_events(scene_trace(frames)):
                rows.append({"run": label, "scene_id": scene_id, "seed": int(seed), **event})
    return pd.DataFrame(rows, columns=["run", "scene_id", "seed", "kind", "time_s", "sim_speed_before_mps",
                                       "sim_speed_at_mps", "followed", "inside_corridor", "met"])


def summary_lines(events: pd.DataFrame) -> list[str]:
    """Per run and kind: the events met in the log's situation (a stop moving, a start standing, inside the
    corridor) out of all, and how many of those were followed, with the Wilson 95 % interval."""
    lines = []
    for label in dict.fromkeys(events["run"]):
        parts = []
        for kind, situation in (("stop", "moving"), ("start", "standing")):
            rows = events[(events["run"] == label) & (events["kind"] == kind)]
            met = rows[rows["met"]]
            parts.append(f"{len(met)}/{len(rows)} {kind}s met {situation}, followed {fraction(met)}")
        lines.append(f"{label}: " + "; ".join(parts))
    return lines


def fraction(rows: pd.DataFrame) -> str:
    """``k/n (p %, lo-hi)`` of the followed rows, ``0/0`` without any."""
    k, n = int(rows["followed"].sum()), len(rows)
    if n == 0:
        return "0/0"
    low, high = wilson_interval(k, n)  # percent
    return f"{k}/{n} ({100 * k / n:.0f} %, {low:.0f}-{high:.0f})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.tools.speed_events", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="closed-loop evaluate.py run folders, each optionally =LABEL")
    parser.add_argument("--out", type=Path, default=Path("outputs/speed_events"))
    args = parser.parse_args(argv)
    with one_line_errors():
        events = speed_events(labelled_runs(args.runs))
    write_text_atomic(args.out / "speed_events.csv", events.to_csv(index=False, float_format="%.3f"))
    for line in summary_lines(events):
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

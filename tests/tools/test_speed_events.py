"""pipelines.tools.speed_events on hand-built rollouts: a logged ego that stops at 5 s and starts again at 10 s,
driven three ways (as the log, at constant speed, stopping and staying), with the events counted, met and followed
as the rules in the module's docstring give them by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipelines.tools.speed_events import main, speed_events

DT = 0.1


def positions(speed: np.ndarray) -> np.ndarray:
    """x along a straight road from speeds per frame (the backward difference gives them back)."""
    return np.concatenate([[0.0], np.cumsum(speed[1:] * DT)])


def logged_speed(t: np.ndarray) -> np.ndarray:
    """10 m/s, braking to 0 from 4 s to 5 s, standing until 10 s, 10 m/s again from 11 s."""
    return np.interp(t, [0, 4, 5, 10, 11, 15], [10, 10, 0, 0, 10, 10])


def rollout_folder(root, sims: dict[str, np.ndarray]):
    t = np.arange(0, 15.0 + 1e-9, DT)
    log_x = positions(logged_speed(t))
    rows = []
    for scene, sim_speed in sims.items():
        sim_x = positions(sim_speed(t))
        rows.append(pd.DataFrame({"scene_id": scene, "seed": 0, "step": np.arange(len(t)), "time_s": t,
                                  "simulated": True, "sim_x": sim_x, "sim_y": 0.0, "sim_yaw": 0.0, "log_x": log_x,
                                  "log_y": 0.0, "log_yaw": 0.0}))
    (root / "rollouts").mkdir(parents=True)
    pd.concat(rows).to_parquet(root / "rollouts" / "part-000.parquet")
    return root


def test_stops_and_starts_are_met_and_followed_as_the_rules_say(tmp_path, capsys):
    run = rollout_folder(tmp_path / "run", {
        "as_log": logged_speed,
        "constant": lambda t: np.full_like(t, 10.0),  # never stops (and leaves the logged ego behind: same path)
        "stays": lambda t: np.interp(t, [0, 4, 5, 15], [10, 10, 0, 0]),  # stops and never starts
    })
    events = speed_events({"run": run}).set_index(["scene_id", "kind"])
    assert sorted(events.index) == sorted((s, k) for s in ("as_log", "constant", "stays") for k in ("stop", "start"))
    assert 4.0 < events.loc[("as_log", "stop"), "time_s"] < 5.5  # the first standing frame (smoothed speeds)
    assert 9.5 < events.loc[("as_log", "start"), "time_s"] <= 10.0  # the last standing one
    assert events.loc[("as_log", "stop"), ["met", "followed"]].tolist() == [True, True]
    assert events.loc[("as_log", "start"), ["met", "followed"]].tolist() == [True, True]
    assert events.loc[("constant", "stop"), ["met", "followed"]].tolist() == [True, False]  # met moving, drove on
    assert events.loc[("constant", "start"), "met"] == False  # noqa: E712 (already moving: not a test of a start)
    assert events.loc[("stays", "stop"), ["met", "followed"]].tolist() == [True, True]
    assert events.loc[("stays", "start"), ["met", "followed"]].tolist() == [True, False]  # standing, stayed
    assert main([f"{run}=model", "--out", str(tmp_path / "out")]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "model: 3/3 stops met moving, followed 2/3 (67 %, 21-94); 2/3 starts met standing, followed 1/2 (50 %, 9-91)"]
    assert len(pd.read_csv(tmp_path / "out" / "speed_events.csv")) == 6


def test_a_folder_without_rollouts_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as stopped:
        main([str(tmp_path), "--out", str(tmp_path / "out")])
    assert stopped.value.code == 1
    assert capsys.readouterr().err.startswith(f"error: {tmp_path}: no rollouts/part-*.parquet")

"""Bird's-eye-view renders: the drawn artists against the scene they come from (hand-made scenes, so every
expected value is known), the rollout animation's frame count, and the command line's outputs and errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from PIL import Image

from modules.metrics.boxes import box_corners, footprint_boxes
from pipelines.closed_loop.footprint import EgoFootprint
from pipelines.closed_loop.policy import Plan
from pipelines.closed_loop.scenes import EvalScene
from pipelines.closed_loop.simulator import Rollout, agent_boxes
from pipelines.features import index_scene
from pipelines.visualise.__main__ import main
from pipelines.visualise.bev import animate_rollout, plot_rollout_overview, render_frame, render_scene_frames

F = 40  # frames at 10 Hz
YAW = 0.6  # the ego's heading: not axis-aligned, so a swapped sine or cosine shows
START = np.array([1000.0, 2000.0])
HEADING = np.array([np.cos(YAW), np.sin(YAW)])
NUPLAN = EgoFootprint(5.176, 2.297, 1.461)  # a centre offset, so the box is not centred on the pose
# track id -> (offset from the ego's first position, frames it is observed in)
TRACKS = {1: ((15.0, 5.0), range(F)), 2: ((-20.0, -10.0), range(20)), 3: ((500.0, 0.0), range(F)),
          4: ((30.0, -20.0), range(F))}


def lane(origin: np.ndarray, points: int = 20) -> np.ndarray:
    """A straight 90 m lane [P, 6] along the ego's heading from ``origin``: centre, left, right (3.5 m wide)."""
    centre = origin + np.linspace(-30.0, 60.0, points)[:, None] * HEADING
    normal = np.array([-HEADING[1], HEADING[0]]) * 1.75
    return np.concatenate([centre, centre + normal, centre - normal], axis=1)


def square(centre, half: float = 2.0, points: int = 13) -> np.ndarray:
    angles = np.linspace(0.0, 2 * np.pi, points)
    return np.asarray(centre) + half * np.column_stack([np.cos(angles), np.sin(angles)])


def diagonal_scene():
    """The ego drives at 5 m/s along YAW; tracks 1 and 4 park near it, track 2 leaves after frame 19, track
    3 is 500 m away; a lane and a crosswalk on the path, and one of each 500 m away (kept by a wide margin)."""
    t = np.arange(F) * 0.1
    ego_xy = START + 5.0 * t[:, None] * HEADING
    frames = np.concatenate([np.asarray(f) for _, f in TRACKS.values()])
    tracks = np.concatenate([np.full(len(f), k) for k, (_, f) in TRACKS.items()])
    agent_xy = np.concatenate([np.tile(START + o, (len(f), 1)) for o, f in TRACKS.values()])
    n = len(frames)
    return index_scene(
        ego_xy=ego_xy, ego_yaw=np.full(F, YAW), timestamp_ns=(t * 1e9).astype(np.int64), goal=START + 300 * HEADING,
        agent_frame=frames, agent_track=tracks, agent_xy=agent_xy, agent_yaw=np.full(n, 0.3, np.float32),
        agent_velocity=np.zeros((n, 2), np.float32), agent_category=np.zeros(n, np.int8),
        agent_extent=np.tile([4.5, 1.9], (n, 1)), light_frame=np.zeros(0, np.int32),
        light_lane_index=np.zeros(0, np.int64), light_state=np.zeros(0, np.int8),
        lane_geometry=np.stack([lane(START), lane(START + [500.0, 0.0])]), lane_has_light=np.zeros(2, bool),
        crosswalks=np.stack([square(START + [10.0, 2.0]), square(START + [500.0, 0.0])]), margin_m=1000.0)


@pytest.fixture(scope="module")
def scene():
    return diagonal_scene()


def pose_at(scene, t: int) -> np.ndarray:
    return np.append(scene.ego_xy[t], scene.ego_yaw[t])


def draw(scene, t: int, **kwargs):
    ax = Figure().add_subplot()
    return render_frame(ax, scene, t, pose_at(scene, t), NUPLAN, **kwargs)


def collection(ax, gid: str):
    (found,) = [c for c in ax.collections if c.get_gid() == gid]
    return found


def line(ax, gid: str):
    (found,) = [ln for ln in ax.lines if ln.get_gid() == gid]
    return found


def polygons(ax, gid: str) -> list[np.ndarray]:
    """The drawn rings of a collection, without the closing vertex."""
    return [p.vertices[:-1] for p in collection(ax, gid).get_paths()]


def test_the_ego_box_is_the_metrics_footprint(scene):
    ax = draw(scene, 30)
    expected = box_corners(footprint_boxes(torch.as_tensor(pose_at(scene, 30)), NUPLAN.length, NUPLAN.width,
                                           NUPLAN.centre_offset)).numpy()
    (ego,) = polygons(ax, "ego")
    np.testing.assert_allclose(ego, expected, atol=1e-9)
    # the offset moves the box ahead of the pose, along the heading
    np.testing.assert_allclose(ego.mean(axis=0), scene.ego_xy[30] + NUPLAN.centre_offset * HEADING, atol=1e-9)


@pytest.mark.parametrize("t, drawn", [(10, (1, 2, 4)), (30, (1, 4))])
def test_agents_present_and_inside_the_window_are_drawn(scene, t, drawn):
    ax = draw(scene, t)
    centres = sorted(map(tuple, np.round([p.mean(axis=0) for p in polygons(ax, "agents")], 6)))
    assert centres == sorted(map(tuple, np.round([START + TRACKS[k][0] for k in drawn], 6)))
    first = polygons(ax, "agents")[0]
    np.testing.assert_allclose(np.linalg.norm(first[0] - first[1]), 4.5, atol=1e-5)  # length along yaw 0.3
    np.testing.assert_allclose(np.linalg.norm(first[1] - first[2]), 1.9, atol=1e-5)


def test_the_window_is_the_ego_plus_minus_half_the_extent(scene):
    ax = draw(scene, 30)
    x, y = scene.ego_xy[30]
    np.testing.assert_allclose(ax.get_xlim(), (x - 50, x + 50))
    np.testing.assert_allclose(ax.get_ylim(), (y - 50, y + 50))
    narrow = draw(scene, 30, extent_m=20.0)
    np.testing.assert_allclose(narrow.get_xlim(), (x - 10, x + 10))
    assert len(polygons(narrow, "agents")) == 1  # track 4 is 33 m away


def test_lanes_are_left_then_reversed_right_and_far_map_elements_are_dropped(scene):
    ax = draw(scene, 30)
    (ring,) = polygons(ax, "lanes")
    near = lane(START)
    np.testing.assert_allclose(ring, np.concatenate([near[:, 2:4], near[::-1, 4:6]]))
    (crosswalk,) = polygons(ax, "crosswalks")
    np.testing.assert_allclose(crosswalk, square(START + [10.0, 2.0]))


def test_the_future_is_a_dashed_green_line_ending_in_a_circle(scene):
    future = scene.ego_xy[31:61]
    ax = draw(scene, 30, future=future)
    gt, end = line(ax, "future"), line(ax, "future_end")
    assert gt.get_linestyle() == "--" and to_rgba(gt.get_color()) == to_rgba("green")
    np.testing.assert_allclose(gt.get_xydata(), future)
    np.testing.assert_allclose(end.get_xydata(), future[-1:])
    assert end.get_marker() == "o" and to_rgba(end.get_color()) == to_rgba("green")


def fake_plan(scene, rows: int = 1) -> Plan:
    """Two modes (weights 0.42 and 0.58), three samples, a straight plan: world frame, ``rows`` scenes."""
    ahead = scene.ego_xy[10] + np.linspace(1.0, 15.0, 15)[:, None] * HEADING
    modes = np.stack([ahead, ahead + [0.0, 3.0]])
    poses = np.column_stack([ahead, np.full(15, YAW)])
    return Plan(np.arange(1, 16) * 0.2, np.repeat(poses[None], rows, axis=0),
                {"modes": np.repeat(modes[None], rows, axis=0), "mode_probs": np.tile([0.42, 0.58], (rows, 1)),
                 "samples": np.repeat(np.stack([ahead, ahead + 1.0, ahead - 1.0])[None], rows, axis=0),
                 "sample_probs": np.full((rows, 3), 1 / 3)})


def test_the_plan_draws_modes_with_their_weights_samples_and_the_executed_plan(scene):
    plan = fake_plan(scene)
    ax = draw(scene, 10, plan=plan, plan_index=0)
    modes, samples = collection(ax, "modes"), collection(ax, "samples")
    assert len(modes.get_segments()) == 2 and len(samples.get_segments()) == 3
    labels = {t.get_text(): tuple(t.get_position()) for t in ax.texts if t.get_gid() == "mode_prob"}
    assert labels == {"0.42": tuple(plan.extras["modes"][0, 0, -1]), "0.58": tuple(plan.extras["modes"][0, 1, -1])}
    assert samples.get_linestyle()[0][1] is not None  # dotted: a dash pattern; solid lines have none
    assert modes.get_linestyle()[0][1] is None
    executed = line(ax, "plan")
    assert executed.get_linestyle() == "-" and executed.get_linewidth() > modes.get_linewidths()[0]
    np.testing.assert_allclose(executed.get_xydata(), plan.poses[0, :, :2])
    with pytest.raises(ValueError, match="plan_index"):
        draw(scene, 10, plan=plan)


def fake_rollout(scene, start: int, plans: dict[int, Plan]) -> tuple[EvalScene, Rollout]:
    """The log as the rollout, the simulated ego drifting off it by 1 m per second."""
    log = np.column_stack([scene.ego_xy, scene.ego_yaw])[None]
    drift = np.zeros_like(log)
    drift[0, start:, 1] = 0.1 * np.arange(F - start)
    index = np.arange(F)[None]
    mask = index >= start
    eval_scene = EvalScene("s/0", "m", scene, start, F)
    boxes, valid = agent_boxes([scene], F)
    return eval_scene, Rollout(["s/0"], ["m"], 0, scene.timestamp_s[None], log + drift, log, np.ones((1, F), bool),
                               mask, mask & (index > start), boxes, valid, plans)


def gif_frames(path: Path) -> list[np.ndarray]:
    with Image.open(path) as gif:
        assert gif.format == "GIF"
        return [np.asarray(gif.seek(i) or gif.convert("RGB")) for i in range(gif.n_frames)]


def test_the_rollout_gif_has_one_frame_per_step_and_shows_the_latest_plan(scene, tmp_path):
    """Frames 5, 22 and 39 (the last simulated one); the plan made at frame 22 shows from frame 22 on."""
    with_plan = animate_rollout(tmp_path / "plan.gif", *fake_rollout(scene, 5, {22: fake_plan(scene)}), 0, NUPLAN,
                                every=17)
    without = animate_rollout(tmp_path / "none.gif", *fake_rollout(scene, 5, {}), 0, NUPLAN, every=17)
    planned, bare = gif_frames(with_plan), gif_frames(without)
    assert len(planned) == len(bare) == 3
    assert (planned[0] == bare[0]).all() and (planned[1] != bare[1]).any() and (planned[2] != bare[2]).any()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["none.gif", "plan.gif"]  # no temporary file left


def test_the_overview_and_scene_frames_are_written_atomically(scene, tmp_path):
    eval_scene, rollout = fake_rollout(scene, 5, {5: fake_plan(scene)})
    overview = plot_rollout_overview(tmp_path / "overview.png", [eval_scene], rollout, [0], NUPLAN)
    frames = render_scene_frames(scene, [0, 20, F - 1], NUPLAN, tmp_path / "frames.png")
    for path in (overview, frames):
        with Image.open(path) as png:
            assert png.format == "PNG"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames.png", "overview.png"]
    with pytest.raises(ValueError, match="frame 40 is out of range"):
        render_scene_frames(scene, [0, F], NUPLAN, tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()


def test_the_command_renders_a_png_per_scene(shards, tmp_path, capsys):
    assert main(["--shards", str(shards / "lyft" / "validate"), "--scenes", "1", "--frames", "0,50",
                 "--out", str(tmp_path), "--quiet"]) == 0
    (printed,) = capsys.readouterr().out.split()
    assert Path(printed) == tmp_path / "validate_000000.png"
    with Image.open(printed) as png:
        assert png.format == "PNG" and png.width > png.height  # two panels side by side


def test_the_command_draws_a_checkpoints_predictions(shards, checkpoint, tmp_path, capsys):
    split = shards / "lyft" / "validate"
    assert main(["--shards", str(split), "--frames", "40", "--ckpt", str(checkpoint), "--out", str(tmp_path),
                 "--quiet"]) == 0
    assert Path(capsys.readouterr().out.split()[0]).is_file()
    assert main(["--shards", str(split), "--ckpt", str(tmp_path / "none.ckpt"), "--out", str(tmp_path)]) == 1
    assert capsys.readouterr().err.strip() == f"error: checkpoint not found: {tmp_path / 'none.ckpt'}"


def test_missing_shards_are_a_one_line_error_without_traceback(tmp_path):
    run = subprocess.run([sys.executable, "-m", "pipelines.visualise", "--shards", "no/such/split", "--out",
                          str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    (err,) = run.stderr.strip().splitlines()
    assert err.startswith("error: ") and "no shards at no/such/split" in err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("args, message", [
    (["--scene-ids", "validate/000000,validate/999999"], "unknown scene id 'validate/999999' in {split}"),
    (["--frames", "0,5000"], "frame 5000 is out of range for scene validate/000000 in {split}"),
])
def test_bad_scene_or_frame_is_a_one_line_error(shards, args, message, tmp_path, capsys):
    split = shards / "lyft" / "validate"
    message = message.format(split=split)
    assert main(["--shards", str(split), *args, "--out", str(tmp_path), "--quiet"]) == 1
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert err.startswith("error: ") and message in err
    assert not any(tmp_path.iterdir())

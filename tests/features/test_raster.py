"""The BEV rasteriser (pipelines/raster.py) on hand-placed scenes, against an independent computation of which pixel
centres lie inside which shapes (shapely), and the same raster in training and in closed loop."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import shapely
from shapely import affinity
from shapely.geometry import LineString, Polygon, box

from core.contract import InputSpec, RasterConfig, raster_config
from core.errors import InputError
from core.perturbation import EgoPerturbation
from core.scene import LightState
from datamodules.shard_dataset import ShardWindowDataset
from pipelines.closed_loop.policies import ConstantVelocityPolicy
from pipelines.closed_loop.scenes import load_scenes
from pipelines.closed_loop.simulator import Simulator
from pipelines.features import build_sample, build_step, index_scene, sample_frame
from pipelines.raster import fill_polygons, rasterise
from pipelines.visualise.raster_figure import save_raster_figure

F = 40  # frames
CFG = RasterConfig(size_px=64, pixel_m=0.5, history_frames=2, history_stride=2)
EGO_XY, EGO_YAW = np.array([500.0, -200.0]), 0.7  # the ego stands still here, heading 0.7 rad


def channel(cfg: RasterConfig, name: str) -> int:
    return cfg.channel_names.index(name)


def hand_scene(agent_xy=(506.0, -197.0), agent_yaw=-0.4, extent=(4.5, 2.0), lane_state=None, crosswalk=None,
               agent_frames=range(F)):
    """A still ego at EGO_XY, one agent (track 3) seen on ``agent_frames``, one straight lane through the ego
    along its heading (3.5 m wide) whose light is ``lane_state`` on every frame (None: no light), and an optional
    crosswalk ring (Q, 2)."""
    frames = np.asarray(list(agent_frames), np.int32)
    n = len(frames)
    along = np.array([math.cos(EGO_YAW), math.sin(EGO_YAW)])
    left = np.array([-along[1], along[0]])
    centre = EGO_XY + np.linspace(-30, 30, 20)[:, None] * along
    lane = np.concatenate([centre, centre + 1.8 * left, centre - 1.8 * left], axis=1)[None]
    light_frame = np.arange(F, dtype=np.int32) if lane_state is not None else np.zeros(0, np.int32)
    return index_scene(
        ego_xy=np.tile(EGO_XY, (F, 1)), ego_yaw=np.full(F, EGO_YAW), timestamp_ns=np.arange(F) * 100_000_000,
        goal=EGO_XY + 50 * along, agent_frame=frames, agent_track=np.full(n, 3),
        agent_xy=np.tile(agent_xy, (n, 1)).astype(np.float64), agent_yaw=np.full(n, agent_yaw, np.float32),
        agent_velocity=np.zeros((n, 2), np.float32), agent_category=np.zeros(n, np.int8),
        agent_extent=np.tile(extent, (n, 1)), light_frame=light_frame,
        light_lane_index=np.zeros(len(light_frame), np.int64),
        light_state=np.full(len(light_frame), lane_state if lane_state is not None else 0, np.int8),
        lane_geometry=lane, lane_has_light=np.array([lane_state is not None]),
        crosswalks=np.zeros((0, 13, 2)) if crosswalk is None else crosswalk[None], margin_m=100.0)


def pixel_centres_world(cfg: RasterConfig, origin, heading) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of every pixel centre [H, W], inverting the image convention by hand: column c's centre is
    (c + 0.5 - 0.25 W) pixels ahead of the origin, row r's (0.5 H - r - 0.5) pixels to its left."""
    r, c = np.mgrid[0:cfg.size_px, 0:cfg.size_px]
    ahead = (c + 0.5 - cfg.ego_center[0] * cfg.size_px) * cfg.pixel_m
    left = (cfg.ego_center[1] * cfg.size_px - r - 0.5) * cfg.pixel_m
    x = origin[0] + math.cos(heading) * ahead - math.sin(heading) * left
    y = origin[1] + math.sin(heading) * ahead + math.cos(heading) * left
    return x, y


def lit_by(shape, cfg: RasterConfig, origin=EGO_XY, heading=EGO_YAW) -> np.ndarray:
    """bool [H, W]: the pixels whose centre lies inside a shapely shape (world coordinates)."""
    x, y = pixel_centres_world(cfg, origin, heading)
    return shapely.contains_xy(shape, x, y)


def world_box(x, y, yaw, length, width) -> Polygon:
    return affinity.translate(affinity.rotate(box(-length / 2, -width / 2, length / 2, width / 2), yaw,
                                              origin=(0, 0), use_radians=True), x, y)


def raster_at(scene, t, cfg=CFG):
    return rasterise(scene, t, EGO_XY, EGO_YAW, cfg)


def test_a_hand_placed_box_lights_exactly_the_pixels_whose_centre_is_inside_it():
    scene = hand_scene()
    raster = raster_at(scene, 20)
    expected = lit_by(world_box(506.0, -197.0, -0.4, 4.5, 2.0), CFG)
    assert 20 < expected.sum() < 60  # the box covers about 4.5 x 2 / 0.25 = 36 pixels
    np.testing.assert_array_equal(raster[channel(CFG, "agents_t-0")].astype(bool), expected)


@pytest.mark.parametrize("seed", range(3))
def test_the_polygon_filler_matches_shapely_on_random_non_convex_polygons(seed):
    rng = np.random.default_rng(seed)
    angles = np.sort(rng.uniform(0, 2 * np.pi, (5, 9)), axis=1)
    radii = rng.uniform(3, 20, (5, 9))
    centres = rng.uniform(-5, 45, (5, 1, 2))
    polygons = centres + radii[..., None] * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    layers = np.array([0, 1, 1, 0, 1])
    out = fill_polygons(polygons, layers, (2, 40, 40))
    v, u = np.mgrid[0:40, 0:40] + 0.5
    for layer in (0, 1):
        shapes = [Polygon(p) for p, k in zip(polygons, layers, strict=True) if k == layer]
        expected = np.any([shapely.contains_xy(s, u, v) for s in shapes], axis=0)
        np.testing.assert_array_equal(out[layer], expected)


def test_the_ego_lands_at_its_image_centre_facing_plus_x():
    cfg = RasterConfig()  # 224 px at 0.5 m, ego at (0.25, 0.5), the Lyft box 4.87 x 1.85 m
    raster = raster_at(hand_scene(), 20, cfg)
    rows, cols = np.nonzero(raster[channel(cfg, "ego_t-0")])
    assert (cols.mean() + 0.5, rows.mean() + 0.5) == (pytest.approx(56.0, abs=0.1), pytest.approx(112.0, abs=0.1))
    assert cols.max() - cols.min() + 1 == 10 and rows.max() - rows.min() + 1 == 4  # long along +x (columns)
    nuplan = replace(cfg, ego_length=5.176, ego_width=2.297, ego_centre_offset=1.461)  # pose = the rear axle
    rows, cols = np.nonzero(raster_at(hand_scene(), 20, nuplan)[channel(nuplan, "ego_t-0")])
    assert cols.mean() + 0.5 == pytest.approx(56.0 + 1.461 / 0.5, abs=0.1) and rows.mean() + 0.5 == 112.0


def test_a_lane_lights_the_channel_of_its_light_state_and_the_drivable_area_is_its_polygon():
    along = np.array([math.cos(EGO_YAW), math.sin(EGO_YAW)])
    left = np.array([-along[1], along[0]])
    centre = LineString([EGO_XY - 30 * along, EGO_XY + 30 * along])
    lane_area = Polygon([EGO_XY - 30 * along + 1.8 * left, EGO_XY + 30 * along + 1.8 * left,
                         EGO_XY + 30 * along - 1.8 * left, EGO_XY - 30 * along - 1.8 * left])
    lines = ("lanes", "lanes_green", "lanes_yellow", "lanes_red")
    for state, lit in ((None, "lanes"), (LightState.UNKNOWN, "lanes"), (LightState.GREEN, "lanes_green"),
                       (LightState.YELLOW, "lanes_yellow"), (LightState.RED, "lanes_red")):
        raster = raster_at(hand_scene(lane_state=state), 20)
        for name in lines:
            assert raster[channel(CFG, name)].any() == (name == lit), (state, name)
        line = raster[channel(CFG, lit)].astype(bool)
        near = lit_by(centre.buffer(0.5 * math.sqrt(2)), CFG)  # within a pixel's half-diagonal of the line
        assert line.sum() >= CFG.size_px and not (line & ~near).any()
        np.testing.assert_array_equal(raster[channel(CFG, "drivable")].astype(bool), lit_by(lane_area, CFG))


def test_a_crosswalk_is_filled():
    ring = EGO_XY + np.array([[8.0, -6.0], [12.0, -6.0], [12.0, 6.0], [8.0, 6.0]])
    closed = np.concatenate([ring, ring[:1]])
    resampled = np.array([closed[int(i)] + (i % 1) * (closed[int(i) + 1] - closed[int(i)])
                          for i in np.linspace(0, 3.999, 13)])
    raster = raster_at(hand_scene(crosswalk=resampled), 20)
    expected = lit_by(Polygon(resampled), CFG)
    assert expected.sum() > 100
    np.testing.assert_array_equal(raster[channel(CFG, "crosswalks")].astype(bool), expected)


def test_history_channels_hold_the_older_frames_and_nothing_before_the_scene_start():
    """Drawn frames t, t - 2, t - 4 (history_frames 2, stride 2): an agent seen only on frame 16 shows in
    agents_t-2 at t = 20; at t = 2 the older channels are empty; the ego's past only with ego_history."""
    scene = hand_scene(agent_frames=[16])
    raster = raster_at(scene, 20)
    assert [raster[channel(CFG, f"agents_t-{k}")].any() for k in range(3)] == [False, False, True]
    assert raster_at(scene, 18)[channel(CFG, "agents_t-1")].any()
    assert CFG.channel_names[3:4] == ("ego_t-0",) and CFG.num_channels == 3 + 1 + 6
    with_past = replace(CFG, ego_history=True)
    early = rasterise(hand_scene(), 2, EGO_XY, EGO_YAW, with_past)
    assert [early[channel(with_past, f"ego_t-{k}")].any() for k in range(3)] == [True, True, False]
    assert [early[channel(with_past, f"agents_t-{k}")].any() for k in range(3)] == [True, True, False]


def test_the_raster_settings_are_checked():
    assert raster_config(None) is None and raster_config({}) is None
    assert raster_config({"size_px": 112, "pixel_m": 1.0}).size_px == 112
    with pytest.raises(InputError, match="unknown key"):
        raster_config({"size": 112})
    with pytest.raises(InputError, match="raster.pixel_m is out of range"):
        raster_config({"pixel_m": 0})
    with pytest.raises(InputError, match="raster.ego_center is out of range"):
        raster_config({"ego_center": [1.5, 0.5]})


def test_the_raster_comes_with_the_samples_only_when_configured():
    scene, rng = hand_scene(), np.random.default_rng(0)
    plain = InputSpec(frame="ego", causal_len=1, causal_interval=1)
    assert "raster" not in build_sample(scene, 20, plain, 0.0, rng) and "raster" not in build_step(scene, 20, plain)
    with_raster = replace(plain, raster=CFG)
    sample = build_sample(scene, 20, with_raster, 0.0, rng)
    assert sample["raster"].shape == (CFG.num_channels, 64, 64) and sample["raster"].dtype == np.uint8
    np.testing.assert_array_equal(sample["raster"], raster_at(scene, 20))
    np.testing.assert_array_equal(build_step(scene, 20, with_raster)["raster"], sample["raster"])


def test_a_perturbed_sample_draws_the_perturbed_ego_at_the_image_centre_and_the_world_moved():
    """The sample frame is the perturbed ego: its box stays where the logged one is drawn, the lane moves."""
    moving = hand_scene()
    ts = np.arange(F) * 0.1
    moving = replace(moving, ego_xy=EGO_XY + 8.0 * ts[:, None] * np.array([math.cos(EGO_YAW), math.sin(EGO_YAW)]))
    moving = replace(moving, ego_kinematics=np.column_stack([np.gradient(moving.ego_xy, ts, axis=0),
                                                             np.zeros((F, 2)), np.full(F, EGO_YAW), np.zeros((F, 2))]))
    cfg = InputSpec(frame="ego", causal_len=1, causal_interval=1, future_steps=10, raster=CFG)
    always = EgoPerturbation(prob=1.0, lateral_std=1.0, longitudinal_std=0.5, yaw_std=0.3)
    logged = build_sample(moving, 10, cfg, 0.0, np.random.default_rng(1))["raster"]
    perturbed = build_sample(moving, 10, cfg, 0.0, np.random.default_rng(1), ego_perturbation=always)["raster"]
    ego, drivable = channel(CFG, "ego_t-0"), channel(CFG, "drivable")
    np.testing.assert_array_equal(perturbed[ego], logged[ego])
    assert (perturbed[drivable] != logged[drivable]).any()


@pytest.fixture(scope="module")
def raster_features():
    return InputSpec(frame="ego", causal_len=1, causal_interval=1, ego_mode="position", agent_history=12,
                         raster=RasterConfig(size_px=96, pixel_m=0.5, history_frames=3))


def test_the_closed_loop_raster_equals_the_loaders_raster_of_the_same_state(shards, raster_features):
    """The validation loader's sample (no perturbation) and the simulator's input of the same scene and frame,
    before any simulated step: identical rasters."""
    split = shards / "lyft" / "train"
    dataset = ShardWindowDataset(str(split), raster_features, 0.0, 20, 13, shuffle=False, seed=0, sample_stride=37)
    loaded = {sample["sample_id"]: sample["raster"] for sample in dataset}
    scenes = {s.scene_id: s.arrays for s in load_scenes(split, 20, 13, 0, None)}
    simulator = Simulator(raster_features)
    assert len(loaded) > 5
    for sample_id, raster in loaded.items():
        scene_id, t = sample_id.rsplit("@", 1)
        stepped = simulator.inputs([scenes[scene_id]], [int(t)])["raster"][0]
        assert raster.any() and np.array_equal(stepped, raster), sample_id


class Recording(ConstantVelocityPolicy):
    """Constant velocity, keeping every raster it is handed (frame -> [B, C, H, W])."""

    scene_inputs = True  # it reads the raster

    def plan(self, inputs, t):
        self.seen[t] = inputs["raster"]
        return super().plan(inputs, t)

    def reset(self, scenes, seed):
        self.seen = {}


def test_each_closed_loop_step_rasterises_the_simulated_state(shards, raster_features):
    """The rasters a policy gets in closed loop are build_sample's of the simulated ego (not the logged one)."""
    scenes = load_scenes(shards / "lyft" / "train", 20, 13, 10, 30, 2)
    policy = Recording(0.2)
    rollout = Simulator(raster_features).run(scenes, policy, seed=0)
    moved = 0
    for b, scene in enumerate(scenes):
        for t in (20, 35):
            simulated = replace(scene.arrays, ego_xy=rollout.sim_pose[b, :, :2], ego_yaw=rollout.sim_pose[b, :, 2])
            expected = build_sample(simulated, t, raster_features, 0.0, np.random.default_rng(0))["raster"]
            np.testing.assert_array_equal(policy.seen[t][b], expected)
            logged = build_sample(scene.arrays, t, raster_features, 0.0, np.random.default_rng(0))["raster"]
            moved += not np.array_equal(expected, logged)
    assert moved  # constant velocity drifts from the log: the rasters differ from the logged ones


def test_the_raster_figure_is_drawn(tmp_path, raster_features):
    scene = hand_scene(lane_state=LightState.RED)
    origin, heading = sample_frame(scene, 20, raster_features)
    cfg = raster_features.raster
    path = save_raster_figure(rasterise(scene, 20, origin, heading, cfg), cfg, tmp_path / "raster.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(InputError, match="does not match its config"):
        save_raster_figure(np.zeros((3, 96, 96), np.uint8), cfg, tmp_path / "bad.png")


def test_the_raster_benchmark_reports_both_sizes_beside_the_vector_builder(shards, tmp_path):
    from pipelines.tools.bench import bench_raster

    (tmp_path / "shards").symlink_to(shards)
    out = bench_raster(tmp_path, seconds=0.2)
    assert (out["paper"]["size_px"], out["paper"]["channels"], out["sample_cpu"]["size_px"]) == (224, 13, 112)
    for size in out.values():
        assert min(size["rasters_per_s_per_worker"], size["raster_samples_per_s_per_worker"],
                   size["vector_samples_per_s_per_worker"]) > 0


def test_a_scene_without_map_or_agents_draws_only_the_ego():
    """A scene converted without its map (allow_missing_map: no lanes, no crosswalks) and with no agent at all."""
    scene = hand_scene(agent_frames=[])
    bare = replace(scene, lanes=np.zeros((0, 20, 6)), light_onehot=np.zeros((F, 0, 4), np.float32),
                   crosswalks=np.zeros((0, 13, 2)))
    raster = raster_at(bare, 20)
    lit = [name for name, image in zip(CFG.channel_names, raster, strict=True) if image.any()]
    assert lit == ["ego_t-0"]

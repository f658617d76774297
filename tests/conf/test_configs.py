"""Every config group option composes, and the objects they name instantiate."""

from __future__ import annotations

import numpy as np
import pytest
from hydra.utils import instantiate
from omegaconf import OmegaConf

import datamodules.shard_dataset as shard_dataset
from core.config import CONF_DIR as CONF
from core.config import compose_config
from pipelines.features import GOAL_LOOKAHEAD_M, index_scene
from pipelines.tables.table2 import ROWS


def compose_with(name: str, overrides: list[str], hydra_config: bool = False):
    return compose_config(name, overrides, return_hydra_config=hydra_config)


@pytest.mark.parametrize("launcher", ["slurm", "submitit_slurm"])
def test_preprocess_runs_as_a_slurm_job_array(launcher):
    cfg = compose_with("preprocess", [f"hydra/launcher={launcher}", "shard_index=3", "num_shards=8"],
                       hydra_config=True)
    assert cfg.hydra.launcher._target_.endswith("SlurmLauncher")
    assert cfg.shard_index == 3 and cfg.num_shards == 8


@pytest.mark.parametrize("dataset", ["lyft", "nuplan"])
def test_preprocess_dataset_options(dataset):
    cfg = compose_with("preprocess", [f"dataset={dataset}"])
    assert cfg.dataset.name == dataset and cfg.dataset.splits


@pytest.mark.parametrize("trainer", sorted(p.stem for p in (CONF / "trainer").glob("*.yaml")))
def test_every_trainer_composes(trainer):
    cfg = compose_with("train", [f"trainer={trainer}"])
    assert cfg.trainer._target_ == "lightning.pytorch.Trainer"
    if trainer == "ddp_4gpu":
        assert (cfg.trainer.devices, cfg.trainer.num_nodes) == (4, 5)
        assert cfg.trainer.strategy._target_ == "lightning.pytorch.strategies.DDPStrategy"
        assert cfg.trainer.strategy.find_unused_parameters is False
        assert cfg.trainer.precision == "bf16-mixed"


@pytest.mark.parametrize("dataset", ["lyft", "nuplan"])
def test_datamodule_and_model_instantiate(dataset, tmp_path):
    cfg = compose_with("train", [f"dataset={dataset}", f"paths.shards_dir={tmp_path}"])
    assert cfg.datamodule.shards_dir == f"{tmp_path}/{dataset}"
    model = instantiate(cfg.model, _convert_="all")
    assert sum(p.numel() for p in model.parameters()) > 2_000_000


EXPERIMENTS = sorted(str(p.relative_to(CONF / "experiment").with_suffix("")) for p in
                     (CONF / "experiment").rglob("*.yaml"))


def test_all_thirteen_table_2_rows_exist():
    assert sum(e.startswith("ablation/") for e in EXPERIMENTS) == 13


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_composes_and_instantiates(experiment, tmp_path):
    cfg = compose_with("train", [f"experiment={experiment}", f"paths.shards_dir={tmp_path}"])
    model = instantiate(cfg.model, _convert_="all")
    assert model.model is not None
    if experiment.startswith("paper_"):
        assert cfg.trainer.num_nodes == 5 and cfg.model.inputs.perturb_std == 2.0
    if experiment.startswith("ablation/"):
        row = experiment.removeprefix("ablation/")
        datamodule = instantiate(cfg.datamodule, _convert_="all")
        assert built_switches(model, datamodule) == {**BASE_SWITCHES, **ROW_SWITCHES[row]}, row


# --- Table 2: each row's config flips what it claims and nothing else -------------------------------------------

# docs/paper-notes.md, "Table 2 switches": the model-config keys each row sets (every row trains on Lyft).
ROW_SWITCHES = {
    "explicit_ego_features": {"inputs.ego_mode": "full", "inputs.perturb_std": 0.0},
    "ego_dropout": {"inputs.ego_mode": "full", "encoder.ego_dropout": 0.5, "inputs.perturb_std": 0.0},
    "ego_coordinate_only": {"inputs.ego_mode": "position", "inputs.perturb_std": 0.0},
    "std_0": {"inputs.perturb_std": 0.0},
    "std_1": {"inputs.perturb_std": 1.0},
    "std_2": {"inputs.perturb_std": 2.0},
    "std_3": {"inputs.perturb_std": 3.0},
    "wo_causal": {"causal.enabled": False},
    "wo_mpc": {"mpc.enabled": False},
    "wo_sector": {"sector.enabled": False},
    "wo_nms": {"nms.enabled": False},
    "wo_regularization": {"optim.weight_decay": 0.0},
    "wo_auxiliary": {"loss.aux_weight": 0.0},
}
# The paper's values of those keys (PhysVarMix as trained for Table 1).
BASE_SWITCHES = {"inputs.ego_mode": "goal", "inputs.perturb_std": 2.0, "encoder.ego_dropout": 0.0,
                 "causal.enabled": True, "mpc.enabled": True, "sector.enabled": True, "nms.enabled": True,
                 "optim.weight_decay": 0.001, "loss.aux_weight": 0.3}


def built_switches(module, datamodule) -> dict:
    """The Table 2 switches as the built objects hold them: the datamodule's ego mode and origin noise, the
    model's parts, the optimiser's weight decay and the loss weight of the auxiliary term."""
    model = module.model
    return {"inputs.ego_mode": datamodule.input_spec.ego_mode, "inputs.perturb_std": datamodule.perturb_std,
            "encoder.ego_dropout": model.scene_encoder.ego_dropout,
            "causal.enabled": model.causal_network is not None, "mpc.enabled": model.mpc_enabled,
            "sector.enabled": model.sector.enabled, "nms.enabled": model.sampler.enabled,
            "optim.weight_decay": module.configure_optimizers()["optimizer"].param_groups[0]["weight_decay"],
            "loss.aux_weight": module.criterion.weights["aux"]}


def flat(node, prefix: str = "") -> dict:
    out = {}
    for key, value in node.items():
        out.update(flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def test_the_ablation_configs_are_table_2s_rows():
    assert sorted(e.removeprefix("ablation/") for e in EXPERIMENTS if e.startswith("ablation/")) == sorted(ROW_SWITCHES)
    assert [row for row, *_ in ROWS] == list(ROW_SWITCHES)  # the table's rows, in the paper's order


@pytest.mark.parametrize("row", list(ROW_SWITCHES))
def test_each_table_2_row_changes_exactly_its_switches(row):
    """Against PhysVarMix on Lyft, a row's train config differs only in its claimed model keys (and its labels):
    a row that also changed, or silently failed to change, another setting would be a different experiment."""
    base = flat(OmegaConf.to_container(compose_with("train", ["dataset=lyft"])))
    cfg = compose_with("train", [f"experiment=ablation/{row}"])
    ablated = flat(OmegaConf.to_container(cfg))
    changed = {key: ablated.get(key) for key in base.keys() | ablated.keys() if base.get(key) != ablated.get(key)}
    claimed = {f"model.{key}": value for key, value in ROW_SWITCHES[row].items()}
    assert all(base[key] == BASE_SWITCHES[key.removeprefix("model.")] for key in claimed)
    labels = {key: label for key, label, *_ in ROWS}
    assert changed == {**{key: v for key, v in claimed.items() if base[key] != v}, "ablation_row": row,
                       "ablation_label": labels[row], "task_name": "ablation"}
    assert cfg.dataset.name == "lyft"


FRAMES = 300  # 30 s at 10 Hz
SPEED = 5.0


def straight_scene():
    """The ego drives along +x at 5 m/s towards a goal straight ahead; one lane under it, nothing else."""
    t = np.arange(FRAMES) * 0.1
    ego_xy = np.column_stack([100.0 + SPEED * t, np.full(FRAMES, 30.0)])
    centre = np.column_stack([np.linspace(90.0, 300.0, 20), np.full(20, 30.0)])
    lane = np.concatenate([centre, centre + [0, 1.75], centre - [0, 1.75]], axis=1)[None]
    return index_scene(
        ego_xy=ego_xy, ego_yaw=np.zeros(FRAMES), timestamp_ns=(t * 1e9).astype(np.int64), goal=(400.0, 30.0),
        agent_frame=np.zeros(0, np.int64), agent_track=np.zeros(0, np.int64), agent_xy=np.zeros((0, 2)),
        agent_yaw=np.zeros(0, np.float32), agent_velocity=np.zeros((0, 2), np.float32),
        agent_category=np.zeros(0, np.int8), agent_extent=np.zeros((0, 2)), light_frame=np.zeros(0, np.int32),
        light_lane_index=np.zeros(0, np.int64), light_state=np.zeros(0, np.int8), lane_geometry=lane,
        lane_has_light=np.array([False]), crosswalks=np.zeros((0, 13, 2)), margin_m=80.0)


def served_samples(row: str, monkeypatch, tmp_path) -> dict[bool, list[dict]]:
    """The training and validation samples the row's datamodule builds from a one-scene split: its datasets run
    as in training, only the Parquet reading is replaced by the hand-made scene."""
    scene = straight_scene()
    monkeypatch.setattr(shard_dataset.SampleIndex, "scan",
                        classmethod(lambda cls, split_dir, logs=None: cls(("part",), (("scene",),), ((FRAMES,),))))
    monkeypatch.setattr(shard_dataset, "load_maps", lambda *args: {})
    monkeypatch.setattr(shard_dataset, "read_part", lambda *args: [(None, None, scene)])
    cfg = compose_with("train", [f"experiment=ablation/{row}", f"paths.shards_dir={tmp_path}"])
    datamodule = instantiate(cfg.datamodule, _convert_="all")
    return {train: list(datamodule.window_dataset(datamodule.train_split if train else datamodule.val_split, train))
            for train in (True, False)}


@pytest.mark.parametrize("row", [r for r, switches in ROW_SWITCHES.items() if "inputs.perturb_std" in switches])
def test_table_2_data_rows_feed_their_std_and_ego_mode(row, monkeypatch, tmp_path):
    """Data.Std and the ego rows act in the batches: the sample frame's origin is the ego plus N(0, std^2) noise in x
    and y, so the ego's position in it (ego_state0 x, y) has E|.|^2 = 2 std^2 whatever the frame's heading;
    validation is never perturbed. The ego vector is the goal (x-axis towards it: y = 0), the explicit state
    (x, y, cos, sin, vx, vy, 1) or the constant position (0, 0, 0, 0, 0, 0, 1) of docs/shards.md."""
    std, mode = ROW_SWITCHES[row]["inputs.perturb_std"], ROW_SWITCHES[row].get("inputs.ego_mode", "goal")
    samples = served_samples(row, monkeypatch, tmp_path)
    assert len(samples[True]) > 100 and samples[False]
    offset = np.array([np.hypot(*s["ego_state0"][:2]) for s in samples[True]])
    if std == 0:
        assert offset.max() < 1e-4
    else:  # ~150 windows: the estimate's relative spread is ~3 %
        assert np.sqrt(np.mean(offset**2) / 2) == pytest.approx(std, rel=0.12)
    assert max(np.hypot(*s["ego_state0"][:2]) for s in samples[False]) < 1e-4
    ego = np.concatenate([s["ego"][s["frame_mask"]] for s in samples[True]])
    if mode == "goal":
        assert np.allclose(ego[:, 1], 0.0, atol=1e-3) and (ego[:, 0] > GOAL_LOOKAHEAD_M).all()
        np.testing.assert_array_equal(ego[:, 2:], np.tile([1.0, 0, 0, 0, 0], (len(ego), 1)))
    elif mode == "full":  # heading and velocity along the frame's x-axis, at the origin (no noise)
        np.testing.assert_allclose(ego, np.tile([0, 0, 1.0, 0, SPEED, 0, 1.0], (len(ego), 1)), atol=1e-3)
    else:
        np.testing.assert_array_equal(ego, np.tile([0, 0, 0, 0, 0, 0, 1.0], (len(ego), 1)))

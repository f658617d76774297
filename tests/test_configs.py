"""Every config group option composes, and the objects they name instantiate."""

from __future__ import annotations

import pytest
from hydra.utils import instantiate

from pipelines.config import CONF_DIR as CONF
from pipelines.config import compose_config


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
    if experiment == "ablation/wo_mpc":
        assert cfg.model.mpc.enabled is False
    if experiment == "ablation/ego_coordinate_only":
        assert cfg.model.inputs.ego_mode == "position"

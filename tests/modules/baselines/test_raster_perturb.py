"""The Raster-perturb baseline end to end: its ResNet-50 against torchvision's published parameter counts, its tiny
model trained a few steps on both samples, the checkpoint evaluated closed and open loop through evaluate(), its
closed-loop policy on the simulator's raster, the renders, the configs and Table 1's parameter count."""

from __future__ import annotations

import baseline_checks as checks
import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from torch import nn

from core.config import compose_config
from core.errors import InputError
from modules.baselines.raster_perturb import RasterPerturb, RasterPerturbModule
from modules.resnet import ResNet
from pipelines.closed_loop.policies import OneFramePolicy
from pipelines.setting_checks import check_choices

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TORCHVISION_RESNET50 = 25_557_032  # torchvision.models.resnet50(): 3 input channels, the 1000-way fc
TORCHVISION_RESNET50_BACKBONE = 23_508_032  # the same without fc (2048 x 1000 + 1000)


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_the_resnet50_has_torchvisions_parameter_count_and_shapes():
    backbone = ResNet(3)
    assert count(backbone) == TORCHVISION_RESNET50_BACKBONE
    assert count(backbone) + count(nn.Linear(backbone.out_features, 1000)) == TORCHVISION_RESNET50
    assert [len(stage) for stage in backbone.stages] == [3, 4, 6, 3] and backbone.out_features == 2048
    # the stem is the only part that sees the channels: 7 x 7 x (C - 3) x 64 more weights for C channels
    assert count(ResNet(13)) - count(backbone) == 7 * 7 * 10 * 64
    with torch.no_grad():
        features = ResNet(5, (1, 1, 1, 1), 8).eval()(torch.rand(2, 5, 64, 64))
    assert features.shape == (2, 8 * 8 * 4)  # the last stage: 8 x 2^3 inner, 4 x that out


@pytest.fixture(scope="module")
def raster_checkpoints(cfg_train, tmp_path_factory):
    """Raster-perturb's tiny model trained 3 steps on each sample (the ego perturbation on): dataset -> last.ckpt."""
    return checks.train_tiny(cfg_train, tmp_path_factory, "raster_perturb")


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_raster_perturb_trains_and_its_checkpoint_names_its_policy(raster_checkpoints, dataset):
    module = checks.check_trained(raster_checkpoints[dataset], "raster_perturb", RasterPerturbModule)
    inputs = module.hparams["inputs"]
    assert inputs["frame"] == "ego" and inputs["ego_perturb"]["prob"] == 0.5
    footprint = compose_config("train", [f"dataset={dataset}"]).footprint  # the dataset's ego box, resolved
    assert (inputs["raster"]["ego_length"], inputs["raster"]["ego_centre_offset"]) == (footprint.length,
                                                                                      footprint.centre_offset)


@pytest.mark.parametrize("dataset", checks.DATASETS)
def test_raster_perturb_evaluates_closed_and_open_loop_by_its_checkpoint(raster_checkpoints, cfg_eval, tmp_path,
                                                                         dataset):
    checks.check_evaluates(raster_checkpoints[dataset], cfg_eval, tmp_path, dataset, "raster_perturb")


def test_the_closed_loop_policy_drives_the_models_trajectory_on_the_simulators_raster(raster_checkpoints, shards):
    module, scenes, inputs = checks.simulator_step(raster_checkpoints["lyft"], shards)
    assert inputs["raster"].shape == (2, module.model.raster.num_channels, 32, 32)
    assert inputs["raster"].dtype == np.uint8
    plan = OneFramePolicy(module.model, 0.2).plan(inputs, 30)
    raster = torch.from_numpy(inputs["raster"])
    with torch.no_grad():
        local = module.model({"raster": raster}).trajectories
        blank = module.model({"raster": torch.zeros_like(raster)}).trajectories
    checks.check_plan_is_the_trajectory_from_the_ego_pose(plan, local, scenes)
    assert not torch.allclose(blank, local)  # the plan depends on the raster


def test_the_bev_renders_a_raster_perturb_checkpoint(raster_checkpoints, shards, tmp_path):
    checks.check_renders(raster_checkpoints["lyft"], shards, tmp_path)


def test_paper_size_has_table_1s_parameter_count(capsys):
    count_ = checks.check_paper_size("baseline/raster_perturb", 23.6e6, capsys)
    # ResNet-50 (13 raster channels in its stem) + Linear(2048, 15 x 3)
    assert count_ == TORCHVISION_RESNET50_BACKBONE + 7 * 7 * 10 * 64 + 2048 * 45 + 45


def test_size_sample_cpu_sizes_the_resnet_and_the_raster_without_encoder_keys(tmp_path):
    check_choices({"experiment": "baseline/raster_perturb", "size": "sample_cpu"})
    cfg = compose_config("train", ["experiment=baseline/raster_perturb", "size=sample_cpu",
                                   f"paths.shards_dir={tmp_path}"])
    assert "transformer" not in cfg.model and "encoder" not in cfg.model
    assert (cfg.model.inputs.raster.size_px, cfg.model.inputs.raster.pixel_m) == (112, 1.0)
    assert list(cfg.model.backbone.blocks) == [1, 1, 1, 1] and cfg.trainer.max_steps == 1000
    module = instantiate(cfg.model, _convert_="all")
    assert module.policy == "raster_perturb" and module.model.backbone.out_features == 512
    datamodule = instantiate(cfg.datamodule, _convert_="all")
    assert datamodule.input_spec.raster.size_px == 112 and datamodule.ego_perturbation.prob == 0.5
    # the vector models keep the encoder's CPU widths (conf/size_model/sample_cpu_vector_encoder.yaml)
    for model in ("physvarmix", "bc_perturb", "ccil", "vector_chauffeur"):
        vector = compose_config("train", [f"model={model}", "size=sample_cpu"]).model
        assert (vector.transformer.d_model, vector.encoder.local_layers, vector.encoder.global_layers) == (64, 1, 1)


def test_the_model_needs_a_raster_of_its_shape():
    inputs = compose_config("train", ["experiment=baseline/raster_perturb"]).model.inputs
    spec = {**dict(inputs), "raster": None}
    with pytest.raises(InputError, match="model.inputs.raster must be set"):
        RasterPerturb(spec, {"blocks": [1, 1, 1, 1], "width": 4}, {"xy_scale_per_step": [2.0, 0.2]})
    model = RasterPerturb({**dict(inputs), "raster": {"size_px": 32, "history_frames": 0}},
                          {"blocks": [1, 1, 1, 1], "width": 4}, {"xy_scale_per_step": [2.0, 0.2]})
    assert model({"raster": torch.zeros(2, 8, 32, 32, dtype=torch.uint8)}).trajectories.shape == (2, 1, 15, 3)
    with pytest.raises(InputError, match=r"expects rasters of shape \(8, 32, 32\), got \(8, 64, 64\)"):
        model({"raster": torch.zeros(2, 8, 64, 64, dtype=torch.uint8)})

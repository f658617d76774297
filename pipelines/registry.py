"""The one registry of trained models: a model's name, the one its checkpoints carry (``PlanningModule.policy``),
mapped to its LightningModule and its closed-loop policy; and checkpoint loading, which builds the module a
checkpoint names. It sits in the data layer because it joins both: the model layer never learns of its policies.
Adding a baseline is its model file, its configs and one line here (docs/architecture.md, "Add a policy or
baseline"; tests/modules/baselines/test_registry.py checks the lines against the configs)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import torch

from core.errors import InputError
from modules.baselines.bc_perturb import BCPerturbModule
from modules.baselines.ccil import CCILModule
from modules.baselines.lanegcn import LaneGCNModule
from modules.baselines.raster_perturb import RasterPerturbModule
from modules.baselines.td3_bc import TD3BCModule
from modules.baselines.urban_driver import UrbanDriverModule
from modules.baselines.vector_chauffeur import VectorChauffeurModule
from modules.lightning_module import PhysVarMixModule, read_checkpoint
from modules.planning_module import POLICY_KEY, PlanningModule
from pipelines.closed_loop.policies import (
    BCPerturbPolicy,
    CCILPolicy,
    LaneGCNPolicy,
    ModelPolicy,
    PhysVarMixPolicy,
    RasterPerturbPolicy,
    TD3BCPolicy,
    UrbanDriverPolicy,
    VectorChauffeurPolicy,
)


class Model(NamedTuple):
    """The model's ``PlanningModule`` (``load_checkpoint`` builds it) and the ``ModelPolicy`` evaluation drives it
    with."""

    module: type[PlanningModule]
    policy: type[ModelPolicy]


MODELS: dict[str, Model] = {
    "physvarmix": Model(PhysVarMixModule, PhysVarMixPolicy),
    "bc_perturb": Model(BCPerturbModule, BCPerturbPolicy),
    "ccil": Model(CCILModule, CCILPolicy),
    "vector_chauffeur": Model(VectorChauffeurModule, VectorChauffeurPolicy),
    "lanegcn_perturb": Model(LaneGCNModule, LaneGCNPolicy),
    "raster_perturb": Model(RasterPerturbModule, RasterPerturbPolicy),
    "td3_bc": Model(TD3BCModule, TD3BCPolicy),
    "urban_driver": Model(UrbanDriverModule, UrbanDriverPolicy),
}


def checkpoint_model(checkpoint: Mapping[str, Any], path: str | Path) -> Model:
    """The registry entry of the model that wrote a checkpoint (``read_checkpoint``'s contents): its recorded
    policy name, or PhysVarMix for a checkpoint from before the name was recorded."""
    name = checkpoint.get(POLICY_KEY, PhysVarMixModule.policy)
    if name not in MODELS:
        raise InputError(f"{path}: a checkpoint of policy {name!r}, which this version does not know "
                         f"({', '.join(MODELS)})")
    return MODELS[name]


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> PlanningModule:
    """A train.py checkpoint the user points to, checked by ``read_checkpoint`` (a missing, foreign or unsafe file
    is a one-line error naming it) and loaded by Lightning with ``weights_only`` too, as the module that wrote it."""
    module = checkpoint_model(read_checkpoint(path), path).module
    try:
        return module.load_from_checkpoint(path, map_location=map_location, weights_only=True)
    except Exception as err:  # e.g. the weights of another architecture
        raise InputError(f"{path}: not a {module.__name__.removesuffix('Module')} checkpoint "
                         f"({type(err).__name__}: {err})") from None

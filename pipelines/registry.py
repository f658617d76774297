"""The one registry of trained models: a model's name, the one its checkpoints carry (``PlanningModule.policy``),
mapped to its LightningModule and its closed-loop policy; and checkpoint loading, which builds the module a
checkpoint names. It sits in the data layer because it joins both: the model layer never learns of its policies.
The entries are found, not listed: every ``PlanningModule`` under ``modules/`` that declares a ``policy`` name, with
the policy its ``planning`` names (``PLANNING_POLICIES``). Adding a baseline is its model file and its two configs
(docs/architecture.md, "Add a policy or baseline"; tests/modules/baselines/test_registry.py checks the entries
against the configs)."""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import torch

import modules.baselines
from core.errors import InputError
from modules.lightning_module import PhysVarMixModule, read_checkpoint
from modules.planning_module import CAUSAL_WINDOW, ONE_FRAME, POLICY_KEY, PlanningModule
from pipelines.closed_loop.policies import CausalWindowPolicy, ModelPolicy, OneFramePolicy

# The policy that drives a model, by how the model plans (``PlanningModule.planning``).
PLANNING_POLICIES: dict[str, type[ModelPolicy]] = {ONE_FRAME: OneFramePolicy, CAUSAL_WINDOW: CausalWindowPolicy}


class Model(NamedTuple):
    """The model's ``PlanningModule`` (``load_checkpoint`` builds it) and the ``ModelPolicy`` evaluation drives it
    with."""

    module: type[PlanningModule]
    policy: type[ModelPolicy]


def subclasses(cls: type) -> Iterable[type]:
    """Every subclass of ``cls``, at any depth."""
    for sub in cls.__subclasses__():
        yield sub
        yield from subclasses(sub)


def registry(classes: Iterable[type[PlanningModule]]) -> dict[str, Model]:
    """Name -> Model for the classes that declare their own ``policy`` name, by name. A name declared twice, or a
    ``planning`` without a policy, is a programming error and stops the import with the class named."""
    found: dict[str, Model] = {}
    for cls in classes:
        name = cls.__dict__.get("policy")
        if name is None:  # inherits its parent's name: an abstract or helper class, not a model of its own
            continue
        where = f"{cls.__module__}.{cls.__qualname__}"
        if name in found:
            raise TypeError(f"{where}: policy name {name!r} is already {found[name].module.__qualname__}'s")
        if cls.planning not in PLANNING_POLICIES:
            raise TypeError(f"{where}: planning {cls.planning!r} is none of {', '.join(PLANNING_POLICIES)}")
        found[name] = Model(cls, PLANNING_POLICIES[cls.planning])
    return dict(sorted(found.items()))


def model_classes() -> list[type[PlanningModule]]:
    """The ``PlanningModule`` subclasses of the model layer: PhysVarMix's and every file of ``modules/baselines/``
    (each imported here), not those a test or a user script defines."""
    for info in pkgutil.iter_modules(modules.baselines.__path__, f"{modules.baselines.__name__}."):
        importlib.import_module(info.name)
    return [cls for cls in subclasses(PlanningModule) if cls.__module__.startswith("modules.")]


MODELS: dict[str, Model] = registry(model_classes())


def checkpoint_model(checkpoint: Mapping[str, Any], path: str | Path) -> Model:
    """The registry entry of the model that wrote a checkpoint (``read_checkpoint``'s contents): its recorded
    policy name, or PhysVarMix for a checkpoint from before the name was recorded."""
    name = checkpoint.get(POLICY_KEY, PhysVarMixModule.policy)
    if name not in MODELS:
        raise InputError(f"{path}: a checkpoint of policy {name!r}, which this version does not know "
                         f"({', '.join(MODELS)})")
    return MODELS[name]


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                    overrides: Mapping[str, Any] | None = None) -> PlanningModule:
    """A train.py checkpoint the user points to, checked by ``read_checkpoint`` (a missing, foreign or unsafe file
    is a one-line error naming it) and loaded by Lightning with ``weights_only`` too, as the module that wrote it.
    ``overrides``: sections of its saved hyper-parameters changed for this load (e.g. ``{"mpc": {"max_curvature":
    0.2}}``, merged into the saved ``mpc``): inference settings; the weights stay the checkpoint's."""
    checkpoint = read_checkpoint(path)
    module = checkpoint_model(checkpoint, path).module
    changed = merged_hparams(checkpoint.get("hyper_parameters", {}), overrides or {}, path)
    try:
        return module.load_from_checkpoint(path, map_location=map_location, weights_only=True, **changed)
    except Exception as err:  # e.g. the weights of another architecture, or an override the model does not take
        what = f"with model_overrides {dict(overrides)}" if overrides else \
            f"not a {module.__name__.removesuffix('Module')} checkpoint"
        raise InputError(f"{path}: {what} ({type(err).__name__}: {err})") from None


def merged_hparams(saved: Mapping[str, Any], overrides: Mapping[str, Any], path: str | Path) -> dict[str, Any]:
    """Each overridden top-level hyper-parameter: a section merged key by key into the saved one, a value
    replacing it. A name the checkpoint's module does not have is a one-line error naming the file."""
    unknown = sorted(set(overrides) - set(saved))
    if unknown:
        raise InputError(f"{path}: model_overrides {', '.join(unknown)}: not a setting of this checkpoint's model "
                         f"({', '.join(sorted(saved))})")
    return {key: {**saved[key], **value} if isinstance(saved[key], Mapping) and isinstance(value, Mapping) else value
            for key, value in overrides.items()}

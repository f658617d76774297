"""The one model registry (pipelines/registry.py) against the configs: every baseline experiment's model is
registered, every registered model but PhysVarMix has a baseline experiment, and each entry holds a LightningModule
that writes the entry's name into its checkpoints (the one the model config's ``_target_`` builds) and a
closed-loop ``ModelPolicy``. Broken registries show the check can fail. The registry is found from the classes:
a new ``PlanningModule`` with a ``policy`` name is an entry, with the policy its ``planning`` names, and a name
declared twice or an unknown ``planning`` stops it."""

from __future__ import annotations

from collections.abc import Mapping

import lightning as L
import pytest
from omegaconf import OmegaConf

from core.config import CONF_DIR
from modules.baselines.bc_perturb import BCPerturb, BCPerturbModule
from modules.baselines.lanegcn import LaneGCNModule
from modules.lightning_module import PhysVarMixModule
from modules.planning_module import CAUSAL_WINDOW
from pipelines.closed_loop.policies import CausalWindowPolicy, LogReplayPolicy, ModelPolicy, OneFramePolicy
from pipelines.registry import MODELS, Model, registry


def experiment_models() -> dict[str, str]:
    """conf/experiment/baseline/<file>.yaml -> the model it overrides (``override /model: <name>``)."""
    models = {}
    for path in sorted((CONF_DIR / "experiment" / "baseline").glob("*.yaml")):
        overrides = [entry for entry in OmegaConf.load(path).defaults if "override /model" in entry]
        assert len(overrides) == 1, f"{path.name}: no single `override /model`"
        models[path.stem] = overrides[0]["override /model"]
    return models


def registry_problems(models: Mapping[str, Model], experiments: Mapping[str, str]) -> list[str]:
    """What is wrong with the registry ``models`` for the baseline ``experiments`` (file -> model name)."""
    problems = [f"experiment baseline/{file}: model {name!r} is not registered"
                for file, name in experiments.items() if name not in models]
    problems += [f"{name!r} has no conf/experiment/baseline/*.yaml" for name in models
                 if name != "physvarmix" and name not in experiments.values()]
    for name, (module, policy) in models.items():
        path = f"{module.__module__}.{module.__qualname__}"
        if not (isinstance(module, type) and issubclass(module, L.LightningModule)):
            problems.append(f"{name!r}: {path} is not a LightningModule")
        elif module.policy != name:
            problems.append(f"{name!r}: {path} writes checkpoints named {module.policy!r}")
        config = CONF_DIR / "model" / f"{name}.yaml"
        target = OmegaConf.load(config).get("_target_") if config.is_file() else None
        if target != path:
            problems.append(f"{name!r}: conf/model/{name}.yaml builds {target}, the registry loads {path}")
        if not (isinstance(policy, type) and issubclass(policy, ModelPolicy)):
            problems.append(f"{name!r}: {policy.__qualname__} is not a ModelPolicy")
    return problems


def test_the_registry_matches_the_configs():
    assert registry_problems(MODELS, experiment_models()) == []


@pytest.mark.parametrize("broken, problem", [
    ({k: v for k, v in MODELS.items() if k != "ccil"}, "experiment baseline/ccil: model 'ccil' is not registered"),
    ({**MODELS, "magic": MODELS["bc_perturb"]}, "'magic' has no conf/experiment/baseline/*.yaml"),
    ({**MODELS, "ccil": MODELS["bc_perturb"]}, "'ccil': modules.baselines.bc_perturb.BCPerturbModule writes "
                                               "checkpoints named 'bc_perturb'"),
    ({**MODELS, "ccil": MODELS["ccil"]._replace(module=BCPerturb)},
     "'ccil': modules.baselines.bc_perturb.BCPerturb is not a LightningModule"),
    ({**MODELS, "ccil": MODELS["ccil"]._replace(policy=LogReplayPolicy)},
     "'ccil': LogReplayPolicy is not a ModelPolicy"),
])
def test_a_broken_registry_is_reported(broken, problem):
    assert any(p.startswith(problem) for p in registry_problems(broken, experiment_models()))


def test_a_declared_policy_name_is_an_entry_with_the_policy_its_planning_names():
    class NewBaseline(BCPerturbModule):  # a new file's module: its name and, by its planning, its policy
        policy = "new_baseline"

    class NewWindowBaseline(BCPerturbModule):
        policy = "new_window_baseline"
        planning = CAUSAL_WINDOW

    class Helper(BCPerturbModule):  # no name of its own: not an entry
        pass

    found = registry([PhysVarMixModule, BCPerturbModule, NewBaseline, NewWindowBaseline, Helper])
    assert found == {"bc_perturb": Model(BCPerturbModule, OneFramePolicy),
                     "new_baseline": Model(NewBaseline, OneFramePolicy),
                     "new_window_baseline": Model(NewWindowBaseline, CausalWindowPolicy),
                     "physvarmix": Model(PhysVarMixModule, CausalWindowPolicy)}
    assert MODELS["lanegcn_perturb"] == Model(LaneGCNModule, OneFramePolicy)  # a subclass with a name of its own
    assert "new_baseline" not in MODELS  # classes defined outside modules/ are not the platform's


def test_a_name_declared_twice_or_an_unknown_planning_stops_the_registry():
    class Twin(BCPerturbModule):
        policy = "bc_perturb"

    class Odd(BCPerturbModule):
        policy = "odd"
        planning = "telepathy"

    with pytest.raises(TypeError, match=r"Twin: policy name 'bc_perturb' is already BCPerturbModule's"):
        registry([BCPerturbModule, Twin])
    with pytest.raises(TypeError, match=r"Odd: planning 'telepathy' is none of one_frame, causal_window"):
        registry([Odd])

"""Parameter count per component of a model config (`python -m modules.summary [hydra overrides]`): PhysVarMix's
by default, a baseline's with `experiment=baseline/<name>` (or `model=<name>`); `size=`, `recipe=` apply too.

The last line is `total_params=<integer>`.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from hydra.utils import instantiate
from omegaconf import DictConfig
from torch import nn

from core.config import compose_config

# Overrides of these train-config groups (and of model.* keys) are passed as they are; any other is a key of the
# model config ("encoder.local_layers=2" is model.encoder.local_layers).
TRAIN_GROUPS = ("experiment", "model", "size", "recipe")


def compose_model_config(overrides: Sequence[str] = ()) -> DictConfig:
    """The train config's model (conf/model/physvarmix.yaml unless a group override picks another) with Hydra
    overrides applied (e.g. "encoder.local_layers=2", "experiment=baseline/bc_perturb")."""
    def qualified(override: str) -> str:
        key = override.split("=", 1)[0].lstrip("+~")
        return override if key in TRAIN_GROUPS or key.startswith("model.") else f"model.{override}"

    return compose_config("train", [qualified(o) for o in overrides]).model


def trainable_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def parameter_counts(model: nn.Module) -> dict[str, int]:
    """Trainable parameters per component: the model's children, the scene encoder's split into its parts."""
    counts = {}
    for name, child in model.named_children():
        parts = child.named_children() if name == "scene_encoder" else [("", child)]
        for part, module in parts:
            counts[f"{name}.{part}" if part else name] = trainable_parameters(module)
    return counts


def main(overrides: Sequence[str]) -> None:
    model = instantiate(compose_model_config(overrides)).model
    counts = parameter_counts(model)
    width = max(map(len, counts))
    for name, count in counts.items():
        print(f"{name:<{width}}  {count:>10,}")
    print(f"total_params={trainable_parameters(model)}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m modules.summary", description=__doc__)
    parser.add_argument("overrides", nargs="*", help='model config keys, e.g. "encoder.local_layers=2", or '
                        '"experiment=baseline/bc_perturb", "size=sample_cpu"')
    main(parser.parse_args().overrides)

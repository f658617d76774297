"""Parameter count per component of the model config (`python -m modules.summary [hydra overrides]`).

The last line is `total_params=<integer>`.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from hydra.utils import instantiate
from omegaconf import DictConfig
from torch import nn

from pipelines.config import compose_config


def compose_model_config(overrides: Sequence[str] = ()) -> DictConfig:
    """conf/model/physvarmix.yaml with Hydra overrides applied (e.g. "encoder.local_layers=2")."""
    return compose_config("train", [f"model.{o}" for o in overrides]).model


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
    parser.add_argument("overrides", nargs="*", help='of conf/model/physvarmix.yaml, e.g. "encoder.local_layers=2"')
    main(parser.parse_args().overrides)

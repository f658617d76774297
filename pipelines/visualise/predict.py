"""The model's predictions on chosen (scene, frame) pairs as a world-frame Plan, for the renders: the same
samples validation builds (no perturbation), one forward pass."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.utils.data.dataloader import default_collate

from core.contract import InputSpec
from core.scene import SceneArrays
from pipelines.closed_loop.policies import output_plan
from pipelines.closed_loop.policy import Plan
from pipelines.features import build_sample, sample_frame


@torch.no_grad()
def predicted_plan(model: nn.Module, items: list[tuple[SceneArrays, int]], features: InputSpec,
                   step_s: float) -> Plan:
    """Row i of the Plan is the prediction at frame t of scene s for items[i] = (s, t), by any trained model
    (PhysVarMix: with its modes and samples; a baseline: its trajectory)."""
    was_training = model.training
    model.eval()
    rng = np.random.default_rng(0)
    batch = default_collate([build_sample(s, t, features, 0.0, rng) for s, t in items])
    device = next(model.parameters()).device
    out = model({k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()})
    model.train(was_training)
    frames = [sample_frame(s, t, features) for s, t in items]
    origin, heading = np.stack([o for o, _ in frames]), np.array([h for _, h in frames])
    return output_plan(out, origin, heading, step_s)

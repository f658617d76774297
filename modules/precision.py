"""Float32 islands under mixed precision (``precision: bf16-mixed`` / ``16-mixed``).

Autocast runs the transformers and linear layers in bf16 / fp16; the parts that are small, recurrent or
numerically delicate (the latent LSTM, NMS, the sector constraint, the MPC's Newton systems and Cholesky
solves) run in float32 with autocast switched off, so their results do not depend on the precision setting.
docs/training.md lists where.
"""

from __future__ import annotations

import torch
from torch import Tensor

LOW_PRECISION = (torch.bfloat16, torch.float16)


def full_precision(like: Tensor) -> torch.autocast:
    """A context with autocast off on ``like``'s device: ops inside run in their inputs' dtype."""
    return torch.autocast(device_type=like.device.type, enabled=False)


def float32(tensor: Tensor) -> Tensor:
    """bf16 / fp16 tensors as float32; float32 and float64 ones unchanged (the SLSQP reference is float64)."""
    return tensor.float() if tensor.dtype in LOW_PRECISION else tensor

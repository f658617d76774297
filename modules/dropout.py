"""Dropout whose masks are cut from 64-bit random words, four 16-bit draws to a word.

torch's CPU dropout draws one double per element from its Mersenne Twister, serially (MKL's parallel generator
serves Intel CPUs only): about 15-19 ns an element, a fifth of a ``sample_cpu`` training step spent on the
transformers' 16 M masks (docs/training.md, "Where a training step goes"). Here one ``randint`` word of 64 bits
gives four elements their 16-bit draw, an element is kept when its draw is at or above p's share of the 65,536
values, and the kept values are scaled by 1 / (1 - p) as ``nn.Dropout`` does. The drop probability is p rounded to
a multiple of 1/65,536 (0.1 becomes 0.1000061). Same generator, same seeding, other random numbers: runs with these
masks differ from runs with torch's (``dropout_draws`` chooses; docs/paper-notes.md, "Dropout masks").
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from core.errors import InputError

DropoutDraws = Literal["bits16", "bernoulli"]
DRAWS: tuple[str, ...] = ("bits16", "bernoulli")
_LEVELS = 1 << 16


def check_draws(draws: str) -> None:
    if draws not in DRAWS:
        raise InputError(f"model.transformer.dropout_draws must be one of {', '.join(DRAWS)}, got {draws!r}")


def keep_mask(shape: torch.Size, p: float, device: torch.device) -> Tensor:
    """Bool [shape]: True where an element is kept, each with probability 1 - round(p * 65536) / 65536."""
    count = shape.numel()
    words = torch.randint(-(1 << 63), (1 << 63) - 1, ((count + 3) // 4,), dtype=torch.int64, device=device)
    draws = words.view(torch.int16)[:count].view(shape)
    return draws >= round(p * _LEVELS) - (_LEVELS >> 1)


class _Bits16Dropout(torch.autograd.Function):
    """Saves the bool mask only; backward scales the incoming gradient through the same mask."""

    @staticmethod
    def forward(ctx, x: Tensor, p: float) -> Tensor:
        keep = keep_mask(x.shape, p, x.device)
        ctx.save_for_backward(keep)
        ctx.scale = 1.0 / (1.0 - p)
        return x.mul(keep).mul_(ctx.scale)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        (keep,) = ctx.saved_tensors
        return grad.mul(keep).mul_(ctx.scale), None


def dropout(x: Tensor, p: float, training: bool, draws: DropoutDraws = "bits16") -> Tensor:
    """``F.dropout(x, p, training)`` with the masks ``draws`` names."""
    check_draws(draws)
    if not 0.0 <= p <= 1.0:
        raise InputError(f"dropout probability must be in [0, 1], got {p}")
    if not training or p == 0.0:
        return x
    if draws == "bernoulli":
        return nn.functional.dropout(x, p, True)
    if p == 1.0:
        return x * 0.0
    return _Bits16Dropout.apply(x, p)


class Dropout(nn.Dropout):
    """``nn.Dropout`` (same attribute ``p``, no parameters, so state dicts are unchanged) with a choice of masks."""

    def __init__(self, p: float = 0.5, draws: DropoutDraws = "bits16") -> None:
        super().__init__(p)
        check_draws(draws)
        self.draws = draws

    def forward(self, x: Tensor) -> Tensor:
        return dropout(x, self.p, self.training, self.draws)

    def extra_repr(self) -> str:
        return f"p={self.p}, draws={self.draws}"

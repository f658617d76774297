"""Multi-head self-attention from a packed q/k/v projection, with a hand-written backward that moves each large
tensor once.

Composed from autograd's operations (``EncoderLayer._attention``), a ``sample_cpu`` step spent more time copying
the polyline encoder's [lanes, 20, 3 x 64] projection and its gradient between layouts (permutes made contiguous,
``unbind``'s stacked gradient, transposes before each ``bmm``) than multiplying them: six to eight full copies a
layer. Here the forward makes one copy in (q, k, v head-major, q scaled in place) and one out, and the backward
one in and one out, writing dq, dk and dv straight into one buffer. It computes what the composed version computes
(tests/modules/test_attention.py checks outputs and gradients against it, and gradcheck in float64); it serves
float32 without autocast, the CPU training case, and the composed version serves the rest.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from modules.dropout import keep_mask


class PackedSelfAttention(torch.autograd.Function):
    """projection [B, L, 3E] (q | k | v, heads contiguous within each), an additive mask that broadcasts over
    [B, H, L, L] (or None), heads, the attention-weight dropout p -> [B, L, E]. Every row needs a finite key."""

    @staticmethod
    def forward(ctx, projection: Tensor, bias: Tensor | None, heads: int, p: float) -> Tensor:
        batch, length, packed = projection.shape
        embed = packed // 3
        head_dim = embed // heads
        scale = 1.0 / math.sqrt(head_dim)
        qkv = projection.view(batch, length, 3, heads, head_dim).permute(2, 0, 3, 1, 4).contiguous().view(
            3, batch * heads, length, head_dim)
        q, k, v = qkv.unbind(0)
        q.mul_(scale)
        scores = torch.bmm(q, k.transpose(1, 2))
        if bias is not None:
            scores.view(batch, heads, length, length).add_(bias)
        weights = torch.softmax(scores, dim=-1)
        keep = keep_mask(weights.shape, p, weights.device) if p > 0.0 else None
        out = torch.bmm(_dropped(weights, keep, p), v)
        ctx.save_for_backward(qkv, weights, keep)
        ctx.shape, ctx.scale, ctx.p = (batch, length, heads, head_dim), scale, p
        return out.view(batch, heads, length, head_dim).transpose(1, 2).reshape(batch, length, embed)

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor, None, None, None]:
        qkv, weights, keep = ctx.saved_tensors
        batch, length, heads, head_dim = ctx.shape
        q, k, v = qkv.unbind(0)  # q scaled
        grad = grad_out.reshape(batch, length, heads, head_dim).transpose(1, 2).reshape(
            batch * heads, length, head_dim)
        grads = qkv.new_empty(qkv.shape)
        torch.bmm(_dropped(weights, keep, ctx.p).transpose(1, 2), grad, out=grads[2])
        grad_weights = torch.bmm(grad, v.transpose(1, 2))
        if keep is not None:
            grad_weights.mul_(keep).mul_(1.0 / (1.0 - ctx.p))
        grad_scores = torch._softmax_backward_data(grad_weights, weights, -1, weights.dtype)
        torch.bmm(grad_scores, k, out=grads[0])
        grads[0].mul_(ctx.scale)
        torch.bmm(grad_scores.transpose(1, 2), q, out=grads[1])
        grad_projection = grads.view(3, batch, heads, length, head_dim).permute(1, 3, 0, 2, 4).reshape(
            batch, length, 3 * heads * head_dim)
        return grad_projection, None, None, None


def _dropped(weights: Tensor, keep: Tensor | None, p: float) -> Tensor:
    return weights if keep is None else weights.mul(keep).mul_(1.0 / (1.0 - p))

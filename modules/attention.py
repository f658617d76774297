"""The encoder layer every transformer of the models is built of: ``nn.TransformerEncoderLayer`` with a leaner
training path through its self-attention.

``nn.MultiheadAttention`` copies the packed q/k/v projection into a contiguous [3, L, N, E] tensor and selects
q, k and v from it; in backward each select allocates and zero-fills a full copy of that tensor. For the polyline
encoders' ~2000 lanes x 20 points that was a fifth of a ``sample_cpu`` training step (docs/training.md, "Where a
training step goes"). Here q, k and v are views of the projection (``unbind``, whose backward stacks), and every
operation that computes a value is the one ``nn.MultiheadAttention`` runs, in the same layout and order: the
sequence-first projection matmul, the float mask and its merge, ``scaled_dot_product_attention`` with the same
dropout draws, the output projection. Outputs and gradients are bitwise the same (tests/modules/test_attention.py).
Evaluation keeps the stock path (and its fused inference kernel).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class EncoderLayer(nn.TransformerEncoderLayer):
    """Post-norm encoder layer (MHSA, Add & Norm, ReLU FFN, Add & Norm); parameters and results those of
    ``nn.TransformerEncoderLayer``."""

    def _sa_block(self, x: Tensor, attn_mask: Tensor | None, key_padding_mask: Tensor | None,
                  is_causal: bool = False) -> Tensor:
        attention = self.self_attn
        if not (self.training and attention.batch_first and attention._qkv_same_embed_dim) \
                or attention.bias_k is not None or attention.add_zero_attn:
            return super()._sa_block(x, attn_mask, key_padding_mask, is_causal)
        batch, length, embed = x.shape
        heads = attention.num_heads
        # [L, N, 3E] from the sequence-first view, as nn.MultiheadAttention computes it (the same matmul path)
        projection = F.linear(x.transpose(0, 1), attention.in_proj_weight, attention.in_proj_bias)
        q, k, v = (t.permute(1, 2, 0, 3) for t in projection.unflatten(-1, (3, heads, embed // heads)).unbind(2))
        if is_causal and key_padding_mask is None:  # as nn.MultiheadAttention: the kernel's own causal mask
            mask = None
        else:
            mask, is_causal = merged_mask(attn_mask, key_padding_mask, batch, heads, length), False
        out = F.scaled_dot_product_attention(q, k, v, mask, attention.dropout, is_causal)
        out = out.permute(2, 0, 1, 3).reshape(length * batch, embed)
        out = F.linear(out, attention.out_proj.weight, attention.out_proj.bias).view(length, batch, embed)
        return self.dropout1(out.transpose(0, 1))


def merged_mask(attn_mask: Tensor | None, key_padding_mask: Tensor | None, batch: int, heads: int,
                length: int) -> Tensor | None:
    """The additive mask [N or 1, H or 1, L or 1, L] nn.MultiheadAttention hands to scaled_dot_product_attention,
    built the same way from the layer's float masks (attn_mask [L, L] or [N * H, L, L], key_padding_mask
    [N, L])."""
    if attn_mask is not None and attn_mask.dim() == 2:
        attn_mask = attn_mask.unsqueeze(0)
    if key_padding_mask is not None:
        padding = key_padding_mask.view(batch, 1, 1, length).expand(-1, heads, -1, -1).reshape(batch * heads, 1,
                                                                                               length)
        attn_mask = padding if attn_mask is None else attn_mask + padding
    if attn_mask is None:
        return None
    if attn_mask.size(0) == 1 and attn_mask.dim() == 3:
        return attn_mask.unsqueeze(0)
    return attn_mask.view(batch, heads, -1, length)

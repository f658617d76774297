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

With ``dropout_draws="bits16"`` (the default) the training path also takes its dropout masks from
``modules.dropout`` (four draws to a 64-bit word instead of torch's serial Bernoulli draws) and computes the
attention itself in the batch-first layout: q, k, v in one contiguous copy, the mask added to the scores, a plain
softmax (every row the models pass has a valid key: the polyline's first point, the ego token, the causal
diagonal), the attention-weight dropout, the weighted sum. The same function, other random numbers and another
summation order; ``"bernoulli"`` keeps the path above, bit for bit the stock layer's.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from modules.attention_core import PackedSelfAttention
from modules.dropout import Dropout, DropoutDraws, check_draws, dropout


class EncoderLayer(nn.TransformerEncoderLayer):
    """Post-norm encoder layer (MHSA, Add & Norm, ReLU FFN, Add & Norm); parameters those of
    ``nn.TransformerEncoderLayer``, and its results under ``dropout_draws="bernoulli"``."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float,
                 dropout_draws: DropoutDraws = "bits16", **layer) -> None:
        check_draws(dropout_draws)
        super().__init__(d_model, nhead, dim_feedforward, dropout, **layer)
        self.dropout_draws = dropout_draws
        if dropout_draws != "bernoulli":  # the FFN's and the two residual branches' dropouts
            self.dropout, self.dropout1, self.dropout2 = (Dropout(dropout, dropout_draws) for _ in range(3))

    def _sa_block(self, x: Tensor, attn_mask: Tensor | None, key_padding_mask: Tensor | None,
                  is_causal: bool = False) -> Tensor:
        attention = self.self_attn
        if not (self.training and attention.batch_first and attention._qkv_same_embed_dim) \
                or attention.bias_k is not None or attention.add_zero_attn:
            return super()._sa_block(x, attn_mask, key_padding_mask, is_causal)
        if self.dropout_draws != "bernoulli":
            return self.dropout1(self._attention(x, attn_mask, key_padding_mask, is_causal))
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

    def _attention(self, x: Tensor, attn_mask: Tensor | None, key_padding_mask: Tensor | None,
                   is_causal: bool) -> Tensor:
        """Multi-head self-attention of x [B, L, E] with the layer's float masks, in the batch-first layout:
        ``modules.attention_core`` for float32 outside autocast, else composed from autograd's operations."""
        attention = self.self_attn
        batch, length, embed = x.shape
        heads = attention.num_heads
        head_dim = embed // heads
        projection = F.linear(x, attention.in_proj_weight, attention.in_proj_bias)
        bias = additive_mask(attn_mask, key_padding_mask, batch, heads, length, is_causal, x)
        if projection.dtype == torch.float32 and not torch.is_autocast_enabled(x.device.type) \
                and attention.dropout < 1.0:
            out = PackedSelfAttention.apply(projection, bias, heads, attention.dropout)
        else:
            # [3, B * H, L, D] in one copy; q, k, v are its contiguous slices (unbind's backward: one plain stack)
            q, k, v = projection.view(batch, length, 3, heads, head_dim).permute(2, 0, 3, 1, 4).reshape(
                3, batch * heads, length, head_dim).unbind(0)
            scores = torch.bmm(q * (1.0 / math.sqrt(head_dim)), k.transpose(1, 2)).view(batch, heads, length, length)
            if bias is not None:
                scores = scores + bias.to(scores.dtype)
            weights = dropout(torch.softmax(scores, dim=-1), attention.dropout, True, self.dropout_draws)
            out = torch.bmm(weights.view(batch * heads, length, length).to(v.dtype), v)
            out = out.view(batch, heads, length, head_dim).transpose(1, 2).reshape(batch, length, embed)
        return F.linear(out, attention.out_proj.weight, attention.out_proj.bias)

    def first_token(self, x: Tensor, key_padding_mask: Tensor) -> Tensor:
        """The layer's output at token 0 only, [B, L, E] -> [B, E] (training, post-norm): the query of token 0
        against every key, then its residual, norm and FFN. The same function as ``self(x)[:, 0]``, for an
        encoder whose last layer is read at one token (the scene encoder's ego token)."""
        attention = self.self_attn
        batch, length, embed = x.shape
        heads = attention.num_heads
        head_dim = embed // heads
        weight, bias = attention.in_proj_weight, attention.in_proj_bias
        query = F.linear(x[:, 0], weight[:embed], bias[:embed]).view(batch, heads, 1, head_dim)
        keys, values = F.linear(x, weight[embed:], bias[embed:]).view(batch, length, 2, heads, head_dim).permute(
            2, 0, 3, 1, 4).unbind(0)
        scores = torch.matmul(query * (1.0 / math.sqrt(head_dim)), keys.transpose(-1, -2))
        scores = scores.masked_fill(key_padding_mask.view(batch, 1, 1, length), float("-inf"))
        weights = dropout(torch.softmax(scores, dim=-1), attention.dropout, True, self.dropout_draws)
        attended = torch.matmul(weights, values).view(batch, embed)
        token = x[:, 0] + self.dropout1(F.linear(attended, attention.out_proj.weight, attention.out_proj.bias))
        token = self.norm1(token)
        return self.norm2(token + self._ff_block(token))


def first_token(encoder: nn.TransformerEncoder, tokens: Tensor, key_padding_mask: Tensor) -> Tensor:
    """``encoder(tokens, src_key_padding_mask=key_padding_mask)[:, 0]`` (bool mask, True = padded); in training on
    the lean path (``dropout_draws`` other than ``"bernoulli"``, post-norm) the last layer computes token 0 only."""
    layers = list(encoder.layers)
    last = layers[-1] if layers else None
    if not (encoder.training and isinstance(last, EncoderLayer) and last.dropout_draws != "bernoulli"
            and not last.norm_first and last.self_attn.batch_first and last.self_attn._qkv_same_embed_dim):
        return encoder(tokens, src_key_padding_mask=key_padding_mask)[:, 0]
    x = tokens
    for layer in layers[:-1]:
        x = layer(x, src_key_padding_mask=key_padding_mask)
    token = last.first_token(x, key_padding_mask)
    return token if encoder.norm is None else encoder.norm(token)


def additive_mask(attn_mask: Tensor | None, key_padding_mask: Tensor | None, batch: int, heads: int, length: int,
                  is_causal: bool, like: Tensor) -> Tensor | None:
    """The float masks (attn_mask [L, L] or [B * H, L, L], key_padding_mask [B, L]) as one additive term that
    broadcasts over the scores [B, H, L, L]; the causal mask when ``is_causal`` comes without one."""
    if attn_mask is None and is_causal:
        attn_mask = torch.full((length, length), float("-inf"), dtype=like.dtype, device=like.device).triu(1)
    bias = None if attn_mask is None else attn_mask.view(-1, heads, length, length) if attn_mask.dim() == 3 \
        else attn_mask.view(1, 1, length, length)
    if key_padding_mask is not None:
        padding = key_padding_mask.view(batch, 1, 1, length)
        bias = padding if bias is None else bias + padding
    return bias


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

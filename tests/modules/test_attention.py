"""EncoderLayer's training paths against nn.TransformerEncoderLayer's: under ``dropout_draws="bernoulli"`` the same
outputs, input gradients and weight gradients bit for bit, with the dropout on, for every mask the models pass;
under ``"bits16"`` the same function (dropout off) and, with the dropout on, a direct float64 transcription of
attention with the masks ``modules.dropout`` draws; ``first_token`` against the whole encoder's token 0."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from modules.attention import EncoderLayer, first_token
from modules.attention_core import PackedSelfAttention
from modules.dropout import keep_mask

BATCH, LENGTH, EMBED, HEADS = 48, 12, 32, 4


def stack(layer_class: type[nn.TransformerEncoderLayer], state: dict | None = None, dropout: float = 0.1,
          **layer) -> nn.TransformerEncoder:
    torch.manual_seed(0)
    encoder = nn.TransformerEncoder(layer_class(EMBED, HEADS, EMBED, dropout, batch_first=True, **layer), 2,
                                    enable_nested_tensor=False)
    if state is not None:
        encoder.load_state_dict(state)
    return encoder


def masks(kind: str) -> dict:
    g = torch.Generator().manual_seed(1)
    if kind == "key_padding":  # the polyline and global encoders: padded points / entities, the first key valid
        padding = torch.rand(BATCH, LENGTH, generator=g) < 0.4
        padding[:, 0] = False
        return {"src_key_padding_mask": padding}
    later = torch.ones(LENGTH, LENGTH, dtype=torch.bool).triu(1)
    if kind == "per_row_3d":  # the causal network: [B * heads, L, L], later frames and padding blocked
        blocked = later[None] | (torch.rand(BATCH, 1, LENGTH, generator=g) < 0.3)
        blocked &= ~torch.eye(LENGTH, dtype=torch.bool)
        return {"mask": blocked.repeat_interleave(HEADS, dim=0)}
    return {"mask": later} if kind == "2d" else {}


def train_pass(encoder: nn.TransformerEncoder, x: torch.Tensor, mask: dict) -> list[torch.Tensor]:
    torch.manual_seed(2)  # the same dropout draws
    x = x.clone().requires_grad_()
    out = encoder(x, **mask)
    (out * torch.linspace(-1.0, 1.0, out.numel()).view_as(out)).sum().backward()
    return [out.detach(), x.grad, *(p.grad for p in encoder.parameters())]


@pytest.mark.parametrize("kind", ["key_padding", "per_row_3d", "2d", "none"])
def test_training_matches_the_stock_layer_bit_for_bit(kind, monkeypatch):
    x = torch.randn(BATCH, LENGTH, EMBED, generator=torch.Generator().manual_seed(3))
    stock = stack(nn.TransformerEncoderLayer)
    expected = train_pass(stock, x, masks(kind))

    def refuse(*args, **kwargs):
        raise AssertionError("nn.MultiheadAttention ran in training")

    lean = stack(EncoderLayer, stock.state_dict(), dropout_draws="bernoulli")
    monkeypatch.setattr(nn.MultiheadAttention, "forward", refuse)  # the lean path is what runs
    got = train_pass(lean, x, masks(kind))
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        assert torch.equal(a, b)


def test_evaluation_takes_the_stock_path():
    x = torch.randn(BATCH, LENGTH, EMBED, generator=torch.Generator().manual_seed(4))
    stock = stack(nn.TransformerEncoderLayer).eval()
    lean = stack(EncoderLayer, stock.state_dict()).eval()  # bits16, the default
    for mask in (masks("key_padding"), masks("per_row_3d")):
        assert torch.equal(lean(x, **mask), stock(x, **mask))


@pytest.mark.parametrize("kind", ["key_padding", "per_row_3d", "2d", "none"])
def test_bits16_training_path_is_the_stock_function_without_dropout(kind, monkeypatch):
    x = torch.randn(BATCH, LENGTH, EMBED, generator=torch.Generator().manual_seed(3))
    stock = stack(nn.TransformerEncoderLayer, dropout=0.0)
    expected = train_pass(stock, x, masks(kind))
    lean = stack(EncoderLayer, stock.state_dict(), dropout=0.0, dropout_draws="bits16")
    monkeypatch.setattr(nn.MultiheadAttention, "forward", lambda *a, **k: pytest.fail("stock attention ran"))
    got = train_pass(lean, x, masks(kind))
    for a, b in zip(got, expected, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def reference_attention(projection: torch.Tensor, bias: torch.Tensor, heads: int, p: float, seed: int):
    """softmax(q k^T / sqrt(d) + bias), its dropout with the masks keep_mask draws after ``seed``, times v."""
    batch, length, packed = projection.shape
    head_dim = packed // 3 // heads
    q, k, v = (t.unflatten(-1, (heads, head_dim)).transpose(1, 2) for t in projection.chunk(3, dim=-1))
    weights = torch.softmax(q @ k.transpose(-1, -2) / head_dim ** 0.5 + bias, dim=-1)
    torch.manual_seed(seed)
    keep = keep_mask(torch.Size([batch * heads, length, length]), p, projection.device).view(weights.shape)
    out = (weights * keep / (1 - p)) @ v
    return out.transpose(1, 2).flatten(-2)


def test_packed_attention_against_a_transcription_and_gradcheck():
    g = torch.Generator().manual_seed(6)
    projection = torch.randn(5, 7, 3 * 12, generator=g, dtype=torch.float64, requires_grad=True)
    bias = torch.zeros(5, 1, 1, 7, dtype=torch.float64)
    bias[:, ..., 4:] = float("-inf")  # padded keys
    bias[0, ..., 1:] = float("-inf")  # a row with one valid key
    seed = 9

    def packed(proj):
        torch.manual_seed(seed)
        return PackedSelfAttention.apply(proj, bias, 3, 0.3)

    expected = reference_attention(projection, bias, 3, 0.3, seed)
    got = packed(projection)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
    weights = torch.randn(got.shape, generator=g, dtype=torch.float64)
    (want,) = torch.autograd.grad((expected * weights).sum(), projection)
    (have,) = torch.autograd.grad((packed(projection) * weights).sum(), projection)
    torch.testing.assert_close(have, want, rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(packed, (projection,))


def test_first_token_is_the_encoders_token_zero():
    x = torch.randn(BATCH, LENGTH, EMBED, generator=torch.Generator().manual_seed(7), requires_grad=True)
    padding = masks("key_padding")["src_key_padding_mask"]
    encoder = stack(EncoderLayer, dropout=0.0)
    full = encoder(x, src_key_padding_mask=padding)[:, 0]
    first = first_token(encoder, x, padding)
    torch.testing.assert_close(first, full, rtol=1e-5, atol=1e-6)
    weights = torch.linspace(-1.0, 1.0, full.numel()).view_as(full)
    params = [x, *encoder.parameters()]
    for a, b in zip(torch.autograd.grad((first * weights).sum(), params),
                    torch.autograd.grad((full * weights).sum(), params), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    encoder.eval()
    with torch.no_grad():
        assert torch.equal(first_token(encoder, x, padding), encoder(x, src_key_padding_mask=padding)[:, 0])


@pytest.mark.parametrize("kind", ["key_padding", "per_row_3d"])
def test_the_composed_attention_outside_float32_is_the_stock_function(kind, monkeypatch):
    """float64 (as autocast's lower precisions) takes the composed path, not ``PackedSelfAttention``."""
    x = torch.randn(BATCH, LENGTH, EMBED, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    stock = stack(nn.TransformerEncoderLayer, dropout=0.0).double()
    expected = train_pass(stock, x, masks(kind))
    lean = stack(EncoderLayer, stock.state_dict(), dropout=0.0).double()
    monkeypatch.setattr(PackedSelfAttention, "apply", lambda *a: pytest.fail("the packed path ran"))
    got = train_pass(lean, x, masks(kind))
    for a, b in zip(got, expected, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)

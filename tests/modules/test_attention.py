"""EncoderLayer's training path (q, k, v as views of the projection) against nn.TransformerEncoderLayer's: the same
outputs, input gradients and weight gradients bit for bit, with the dropout on, for every mask the models pass."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from modules.attention import EncoderLayer

BATCH, LENGTH, EMBED, HEADS = 48, 12, 32, 4


def stack(layer_class: type[nn.TransformerEncoderLayer], state: dict | None = None) -> nn.TransformerEncoder:
    torch.manual_seed(0)
    encoder = nn.TransformerEncoder(layer_class(EMBED, HEADS, EMBED, 0.1, batch_first=True), 2,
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

    lean = stack(EncoderLayer, stock.state_dict())
    monkeypatch.setattr(nn.MultiheadAttention, "forward", refuse)  # the lean path is what runs
    got = train_pass(lean, x, masks(kind))
    assert len(got) == len(expected)
    for a, b in zip(got, expected, strict=True):
        assert torch.equal(a, b)


def test_evaluation_takes_the_stock_path():
    x = torch.randn(BATCH, LENGTH, EMBED, generator=torch.Generator().manual_seed(4))
    stock = stack(nn.TransformerEncoderLayer).eval()
    lean = stack(EncoderLayer, stock.state_dict()).eval()
    for mask in (masks("key_padding"), masks("per_row_3d")):
        assert torch.equal(lean(x, **mask), stock(x, **mask))

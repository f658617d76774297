"""modules/dropout.py: the 16-bit masks against a reading of the random words by shifts, their rate in each of the
four quarters of a word, the scaling and gradient, and the config errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from core.errors import InputError
from modules.dropout import Dropout, dropout, keep_mask

P = 0.1
THRESHOLD = round(P * 65536) - 32768  # kept when the signed 16-bit draw is at or above it


def test_the_mask_is_the_words_read_16_bits_at_a_time():
    torch.manual_seed(11)
    keep = keep_mask(torch.Size([7, 5]), P, torch.device("cpu"))  # 35 draws: 9 words, the last one partly used
    torch.manual_seed(11)
    words = torch.randint(-(1 << 63), (1 << 63) - 1, (9,), dtype=torch.int64).numpy().astype(np.uint64)
    # little-endian: element 4 w + i is bits 16 i .. 16 i + 15 of word w, read as a signed 16-bit number
    pieces = [((words >> np.uint64(16 * i)) & np.uint64(0xFFFF)).astype(np.int64) for i in range(4)]
    draws = np.stack(pieces, axis=1).reshape(-1)[:35]
    signed = np.where(draws >= 32768, draws - 65536, draws)
    assert np.array_equal(keep.numpy().reshape(-1), signed >= THRESHOLD)


def test_each_quarter_of_a_word_drops_at_p():
    torch.manual_seed(3)
    count = 1 << 22
    keep = keep_mask(torch.Size([count]), P, torch.device("cpu")).view(-1, 4)
    expected = 1.0 - round(P * 65536) / 65536
    sigma = (expected * (1 - expected) / (count // 4)) ** 0.5
    for quarter in range(4):  # a quarter that never drops (e.g. a sign bit always clear) would show here
        assert abs(keep[:, quarter].double().mean().item() - expected) < 6 * sigma


def test_kept_values_are_scaled_and_the_gradient_goes_through_the_same_mask():
    x = torch.randn(64, 33, requires_grad=True)
    torch.manual_seed(5)
    out = dropout(x, P, training=True)
    torch.manual_seed(5)
    keep = keep_mask(x.shape, P, x.device)
    scale = 1.0 / (1.0 - P)
    assert torch.equal(out != 0, keep & (x != 0))
    assert torch.equal(out[keep], x[keep] * scale)
    out.backward(torch.ones_like(out))
    assert torch.equal(x.grad, keep.float() * scale)


def test_identity_off_training_and_at_zero_rate_zeros_at_rate_one():
    x = torch.randn(10, 4)
    assert dropout(x, P, training=False) is x
    assert dropout(x, 0.0, training=True) is x
    assert torch.equal(dropout(x, 1.0, training=True), torch.zeros_like(x))


def test_bernoulli_draws_are_torchs_dropout():
    x = torch.randn(50, 20)
    torch.manual_seed(8)
    expected = torch.nn.functional.dropout(x, P, True)
    torch.manual_seed(8)
    assert torch.equal(Dropout(P, "bernoulli").train()(x), expected)


def test_bad_settings_are_one_line_errors():
    with pytest.raises(InputError, match="model.transformer.dropout_draws must be one of bits16, bernoulli"):
        Dropout(P, "philox")
    with pytest.raises(InputError, match=r"dropout probability must be in \[0, 1\], got 1.5"):
        dropout(torch.ones(3), 1.5, training=True)

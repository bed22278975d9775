import math

import pytest
import torch

from train.encoding import encoded_dim, positional_encoding


def test_hand_computed_d2_l2():
    # x = (0.25, 0.5); blocks: x, sin(πx), cos(πx), sin(2πx), cos(2πx)
    x = torch.tensor([[0.25, 0.5]], dtype=torch.float64)
    s2 = math.sqrt(0.5)
    expected = torch.tensor([[
        0.25, 0.5,          # x
        s2, 1.0,            # sin(π/4), sin(π/2)
        s2, 0.0,            # cos(π/4), cos(π/2)
        1.0, 0.0,           # sin(π/2), sin(π)
        0.0, -1.0,          # cos(π/2), cos(π)
    ]], dtype=torch.float64)
    torch.testing.assert_close(positional_encoding(x, 2), expected, atol=1e-12, rtol=0)


def test_without_input_block():
    x = torch.tensor([[0.25, 0.5]], dtype=torch.float64)
    full = positional_encoding(x, 3)
    torch.testing.assert_close(positional_encoding(x, 3, include_input=False), full[:, 2:],
                               atol=0, rtol=0)


def test_l0_returns_input_unchanged():
    x = torch.rand(7, 2)
    assert torch.equal(positional_encoding(x, 0), x)


@pytest.mark.parametrize("shape,D,L", [((5,), 2, 6), ((4, 3), 3, 10), ((2, 3, 4), 3, 4)])
def test_shapes_and_leading_batch(shape, D, L):
    x = torch.rand(*shape, D)
    out = positional_encoding(x, L)
    assert out.shape == (*shape, D * (1 + 2 * L)) == (*shape, encoded_dim(D, L))
    # leading dims are independent: encoding a flattened copy gives the same numbers
    torch.testing.assert_close(out.reshape(-1, out.shape[-1]),
                               positional_encoding(x.reshape(-1, D), L), atol=0, rtol=0)


def test_handout_widths():
    assert encoded_dim(3, 10) == 63 and encoded_dim(3, 4) == 27 and encoded_dim(2, 6) == 26


def test_negative_frequencies_rejected():
    with pytest.raises(ValueError, match="num_frequencies"):
        positional_encoding(torch.zeros(1, 2), -1)

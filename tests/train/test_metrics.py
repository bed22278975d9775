import math

import pytest

from train.metrics import psnr


@pytest.mark.parametrize("mse,peak,expected", [
    (1.0, 1.0, 0.0),        # 10·log10(1/1)
    (0.01, 1.0, 20.0),      # 10·log10(100)
    (1e-3, 1.0, 30.0),
    (100.0, 255.0, 10 * math.log10(255**2 / 100)),  # 28.13 dB for 8-bit peak
])
def test_known_values(mse, peak, expected):
    assert psnr(mse, peak) == pytest.approx(expected, abs=1e-9, rel=0)


def test_perfect_match_is_infinite_and_negative_rejected():
    assert psnr(0.0) == math.inf
    with pytest.raises(ValueError):
        psnr(-1.0)

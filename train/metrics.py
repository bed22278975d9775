"""Image quality metrics."""

from __future__ import annotations

import math

import torch


def psnr(mse: float | torch.Tensor, peak: float = 1.0) -> float:
    """PSNR = 10·log10(R² / MSE) in dB, R the peak pixel value; +inf for a perfect match."""
    mse = float(mse)
    if mse < 0:
        raise ValueError(f"mse must be >= 0, got {mse}")
    if mse == 0:
        return math.inf
    return 10.0 * math.log10(peak * peak / mse)

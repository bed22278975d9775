"""Sinusoidal positional encoding (handout §1.1)."""

from __future__ import annotations

import math

import torch


def encoded_dim(in_dim: int, num_frequencies: int, include_input: bool = True) -> int:
    """Width of `positional_encoding`'s output for an input of width `in_dim`."""
    return in_dim * (int(include_input) + 2 * num_frequencies)


def positional_encoding(
    x: torch.Tensor, num_frequencies: int, include_input: bool = True
) -> torch.Tensor:
    """γ(x) = [x, sin(2⁰πx), cos(2⁰πx), …, sin(2^{L-1}πx), cos(2^{L-1}πx)].

    x: [..., D] coordinates.
    Returns [..., D·(include_input + 2L)]; each block has width D, in the handout's order.
    L = 0 returns x unchanged (the "no encoding" configuration).
    """
    if num_frequencies < 0:
        raise ValueError(f"num_frequencies must be >= 0, got {num_frequencies}")
    blocks = [x] if include_input else []
    if num_frequencies > 0:
        # [L] frequencies 2^k·π; broadcasting gives [..., L, D] without a Python loop.
        freqs = math.pi * 2.0 ** torch.arange(num_frequencies, dtype=x.dtype, device=x.device)
        scaled = x.unsqueeze(-2) * freqs.unsqueeze(-1)  # [..., L, D]
        # interleave sin/cos per frequency: [..., L, 2, D] -> [..., 2·L·D]
        sincos = torch.stack((torch.sin(scaled), torch.cos(scaled)), dim=-2)
        blocks.append(sincos.flatten(start_dim=-3))
    return torch.cat(blocks, dim=-1) if len(blocks) > 1 else blocks[0]

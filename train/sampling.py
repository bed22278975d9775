"""Sampling points along rays (handout §2.2)."""

from __future__ import annotations

import torch


def stratified_sampling(
    ray_origins: torch.Tensor,
    ray_directions: torch.Tensor,
    near: float,
    far: float,
    n_samples: int,
    perturb: bool = False,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths t_i = near + (i − 1)/N · (far − near), i = 1..N, and the points o + t_i·d.

    ray_origins, ray_directions: [..., 3] (directions not normalised: t is measured along d).
    perturb: draw one uniform sample inside each bin [t_i, t_i + (far − near)/N) instead.
    Returns ray_points [..., n_samples, 3] and depths [..., n_samples].
    """
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    dtype, device = ray_directions.dtype, ray_directions.device
    i = torch.arange(n_samples, dtype=dtype, device=device)  # i − 1 for i = 1..N
    bin_width = (far - near) / n_samples
    depths = (near + i * bin_width).expand(*ray_directions.shape[:-1], n_samples)
    if perturb:
        jitter = torch.rand(depths.shape, dtype=dtype, device=device, generator=generator)
        depths = depths + jitter * bin_width
    else:
        depths = depths.contiguous()
    ray_points = ray_origins.unsqueeze(-2) + depths.unsqueeze(-1) * ray_directions.unsqueeze(-2)
    return ray_points, depths

"""The torch home of the scene models (`export/format/scene_model.py` documents them and holds
the numpy copy; tests/train/test_scene_model.py ties the two): the rays warped before sampling,
in training, in the reference renderer and so in the exported graph's inputs."""

from __future__ import annotations

import numpy as np
import torch

from export.format.scene_model import FORWARD, MIN_FORWARD_DZ, OBJECT, SceneModel
from train.rays import get_rays


def warp_rays(scene_model: SceneModel | None, origins: torch.Tensor, directions: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(origins', directions', view_directions) [..., 3]: the rays to sample, t between the
    model's `sample_range`, and the world directions the network sees.

    origins, directions: [..., 3] world rays (directions not normalised). Float64 inside, as
    the numpy copy, so the two agree to float32 rounding."""
    if scene_model is None or scene_model.kind == OBJECT:
        return origins, directions, directions
    if scene_model.kind != FORWARD:
        raise ValueError(f"unknown scene model {scene_model.kind!r}")
    dtype = directions.dtype
    o, d = origins.double(), directions.double()
    dz = d[..., 2].clamp_min(MIN_FORWARD_DZ)
    n = scene_model.near_plane
    shift = (n - o[..., 2]) / dz  # onto the near plane z = n
    ox = o[..., 0] + shift * d[..., 0]
    oy = o[..., 1] + shift * d[..., 1]
    ax, ay = scene_model.ndc_scale
    warped_o = torch.stack((ax * ox / n, ay * oy / n, torch.full_like(ox, -1.0)), dim=-1)
    warped_d = torch.stack((ax * (d[..., 0] / dz - ox / n), ay * (d[..., 1] / dz - oy / n),
                            torch.full_like(ox, 2.0)), dim=-1)
    return warped_o.to(dtype), warped_d.to(dtype), directions


BOX_MARGIN = 0.02
"""The warped box grows by this fraction of its half side on every face."""


def warped_box(scene_model: SceneModel, poses, intrinsics, H: int, W: int, near: float,
               far: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(centre, half side per axis) of the axis-aligned box in warped space that holds every
    sample of every pixel of the views (poses [N, 4, 4], intrinsics [N, 3, 3]): the fast
    field's box for a warped scene. Rays are straight in warped space, so the box of their
    end points at t = near and t = far holds them; grown by BOX_MARGIN."""
    corners = []
    for pose, K in zip(np.asarray(poses), np.asarray(intrinsics)):
        origins, directions = get_rays(H, W, torch.as_tensor(K, dtype=torch.float32),
                                       torch.as_tensor(pose, dtype=torch.float32))
        o, d, _ = warp_rays(scene_model, origins.reshape(-1, 3), directions.reshape(-1, 3))
        corners += [o + near * d, o + far * d]
    points = torch.cat(corners)
    low, high = points.amin(0).double(), points.amax(0).double()
    centre, half = 0.5 * (low + high), 0.5 * (high - low) * (1.0 + BOX_MARGIN)
    return tuple(float(c) for c in centre), tuple(float(h) for h in half)

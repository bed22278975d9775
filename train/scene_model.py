"""The torch home of the scene models (`export/format/scene_model.py` documents them and holds
the numpy copy; tests/train/test_scene_model.py ties the two): the rays warped before sampling,
the samples placed and (unbounded) contracted, in training, in the reference renderer and so in
the exported graph's inputs."""

from __future__ import annotations

import numpy as np
import torch

from export.format.scene_model import (FORWARD, MIN_FORWARD_DZ, OBJECT, UNBOUNDED,
                                       UNBOUNDED_CENTER, UNBOUNDED_RADIUS, SceneModel,
                                       to_sample_space)
from train.rays import get_rays
from train.sampling import stratified_sampling


def warp_rays(scene_model: SceneModel | None, origins: torch.Tensor, directions: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(origins', directions', view_directions) [..., 3]: the rays to sample, t between the
    model's `sample_range`, and the world directions the network sees.

    origins, directions: [..., 3] world rays (directions not normalised). Float64 inside, as
    the numpy copy, so the two agree to float32 rounding."""
    if scene_model is None or scene_model.kind in (OBJECT, UNBOUNDED):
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


def contract(points: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's contraction with the L∞ norm (export/format/scene_model.py `contract`):
    [..., 3] -> [..., 3] in [−2, 2]³, the identity on the unit cube. Float64 inside, as the
    numpy copy, so the two agree to float32 rounding."""
    x = points.double()
    r = x.abs().amax(dim=-1, keepdim=True)
    safe = r.clamp_min(1.0)  # no 1/r where it is not used
    return (x * torch.where(r <= 1.0, 1.0, (2.0 - 1.0 / safe) / safe)).to(points.dtype)


def _from_sample_space(s: torch.Tensor) -> torch.Tensor:
    return torch.where(s <= 1.0, s, 1.0 / (2.0 - s.clamp_min(1.0)))


def sample_along_rays(scene_model: SceneModel | None, origins: torch.Tensor,
                      directions: torch.Tensor, near: float, far: float, n_samples: int,
                      perturb: bool = False, generator: torch.Generator | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(points [..., N, 3], depths t [..., N], s [..., N]) of the (warped) rays: the
    handout's stratified samples (`train.sampling.stratified_sampling`, s = t) for object and
    forward scenes; for an unbounded one stratified in s = g(t) between g(near) and g(far)
    (jittered within each bin when `perturb`), t = g⁻¹(s), and the points o + t·d contracted.
    Float32 as the inputs; the numpy copy is `SceneModel.sample_depths` / `warp_samples`."""
    if scene_model is None or not scene_model.contracted:
        points, depths = stratified_sampling(origins, directions, near, far, n_samples,
                                             perturb=perturb, generator=generator)
        return points, depths, depths
    s_near, s_far = float(to_sample_space(near)), float(to_sample_space(far))
    dtype, device = directions.dtype, directions.device
    bin_width = scene_model.sample_spacing(n_samples, near, far)
    s = (s_near + torch.arange(n_samples, dtype=torch.float64, device=device) * bin_width
         ).expand(*directions.shape[:-1], n_samples)
    if perturb:
        jitter = torch.rand(s.shape, dtype=dtype, device=device, generator=generator)
        s = s + jitter.double() * bin_width
    depths = _from_sample_space(s).to(dtype)  # float64 until here, as the numpy copy
    s = s.to(dtype)
    points = origins.unsqueeze(-2) + depths.unsqueeze(-1) * directions.unsqueeze(-2)
    return contract(points), depths, s


def occupancy_threshold(scene_model: SceneModel | None, field, alpha: float, near: float,
                        far: float, n_samples: int) -> float | torch.Tensor:
    """The density above which an occupancy cell of `field` (a FastField) is occupied: the σ
    whose sample step has opacity `alpha`. One number, alpha / the sample spacing, but for
    an unbounded scene one per cell [G, G, G]: its steps beyond the unit cube are
    `step_scale` times longer in the world, so its cells matter at that much lower σ."""
    spacing = (scene_model or SceneModel()).sample_spacing(n_samples, near, far)
    if scene_model is None or not scene_model.contracted:
        return alpha / spacing
    return alpha / (spacing * step_scale(field.cell_centres()))


def unbounded_box() -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(centre, half side per axis) of an unbounded scene's grids: the contracted cube."""
    return tuple(UNBOUNDED_CENTER), (UNBOUNDED_RADIUS,) * 3


def step_scale(points: torch.Tensor) -> torch.Tensor:
    """The torch copy of export/format/scene_model.py `step_scale`: [...] for contracted
    points [..., 3]."""
    r = points.abs().amax(dim=-1)
    return torch.where(r <= 1.0, torch.ones_like(r), 1.0 / (2.0 - r).clamp_min(1e-6) ** 2)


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

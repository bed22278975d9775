"""The visual hull: where the training views' uniform background rules space out.

Rays through background pixels cross nothing, so every occupancy cell that some view sees
through a background pixel is empty. Carving those cells before training keeps samples (and
the fast field's grid cells) on the object from the first step; the box around what is left
is a tighter bound for the grids than the cameras' sphere (`Scene.scene_bounds`).
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F

from train.fast import FastConfig, FastField


@torch.no_grad()
def foreground_mask(images, background=(0.0, 0.0, 0.0), tolerance: float = 2.0 / 255.0,
                    dilate_pixels: int = 2, alpha=None) -> torch.Tensor | None:
    """bool [N, H, W]: pixels that differ from the uniform background (dilated), or None when
    the views show (almost) no uniform background (< 5% of pixels) and no mask makes sense.
    alpha: [N, H, W] the images' opacity when the source has one: then a background pixel is
    one whose alpha is within `tolerance` of 0, whatever its colour (a white object part over
    a white background stays foreground)."""
    if alpha is not None:
        is_bg = torch.as_tensor(alpha, dtype=torch.float32) <= tolerance
    else:
        images = torch.as_tensor(images, dtype=torch.float32)
        bg = torch.as_tensor(background, dtype=torch.float32)
        is_bg = (images - bg).abs().amax(dim=-1) <= tolerance  # [N, H, W]
    if is_bg.float().mean() < 0.05:
        return None
    k = 2 * dilate_pixels + 1
    return F.max_pool2d((~is_bg).float()[:, None], k, stride=1, padding=dilate_pixels)[:, 0] > 0


@torch.no_grad()
def carve_occupancy(field: FastField, images, poses, intrinsics, background=(0.0, 0.0, 0.0),
                    tolerance: float = 2.0 / 255.0, dilate_pixels: int = 2,
                    min_views: int = 1, alpha=None) -> float | None:
    """Visual-hull initialisation: clear every cell some training view sees as background.

    images [N, H, W, 3] (numpy or torch), poses [N, 4, 4] OpenCV c2w, intrinsics [3, 3] or
    [N, 3, 3] (one per view), alpha [N, H, W] or None (`foreground_mask`).
    A pixel is background when all channels are within `tolerance` of `background`; each
    view's foreground mask is dilated by `dilate_pixels` first (a cell covers ~2 pixels at
    100 px), and the carved grid is dilated by one cell, so the hull stays conservative.
    Cells inside fewer than `min_views` views' frustums are cleared too (with 1: no training
    ray crosses them).
    Scenes whose views show (almost) no uniform background are left alone (returns None).
    Returns the occupied fraction.
    """
    poses = torch.as_tensor(poses, dtype=torch.float32)
    K = torch.as_tensor(intrinsics, dtype=torch.float32).expand(len(poses), 3, 3)
    foreground = foreground_mask(images, background, tolerance, dilate_pixels, alpha)
    if foreground is None:
        return None
    N, H, W = foreground.shape

    G = field.config.occupancy_resolution
    centres = field.cell_centres().reshape(-1, 3)  # [G³, 3]
    keep = torch.ones(centres.shape[0], dtype=torch.bool)
    seen = torch.zeros(centres.shape[0], dtype=torch.int64)
    for view in range(N):
        rotation, t = poses[view, :3, :3], poses[view, :3, 3]
        cam = (centres - t) @ rotation  # world -> camera: Rᵀ (x − t)
        z = cam[:, 2]
        u = torch.round(K[view, 0, 0] * cam[:, 0] / z.clamp(min=1e-6) + K[view, 0, 2]).long()
        v = torch.round(K[view, 1, 1] * cam[:, 1] / z.clamp(min=1e-6) + K[view, 1, 2]).long()
        visible = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        seen_empty = torch.zeros_like(keep)
        seen_empty[visible] = ~foreground[view, v[visible], u[visible]]
        keep &= ~seen_empty
        seen += visible
    # a cell no training camera sees lies on no training ray: nothing could be learnt there
    keep &= seen >= min_views
    hull = keep.reshape(G, G, G)
    hull = F.max_pool3d(hull[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0
    field.occupancy.copy_(hull & field.occupancy)
    field.register_buffer("hull", hull.clone(), persistent=False)
    return float(field.occupancy.float().mean())


def fit_box_to_hull(config: FastConfig, images, poses, intrinsics, background=(0.0, 0.0, 0.0),
                    margin_cells: int = 2, alpha=None) -> FastConfig | None:
    """`config` with its box (center, radius) shrunk to the box around the visual hull.

    The scene box from the cameras (`Scene.scene_bounds`) is a conservative sphere bound; the
    object often fills half of it or less per axis, which would leave most of every grid's
    cells (and the occupancy grid's) on empty space; the fitted box has its own half side per
    axis (grid_sample normalises each axis on its own, so cells follow the object's shape).
    The hull is carved on config's box, and the box around its occupied cells (plus
    `margin_cells` occupancy cells, inside the old box) becomes the new box. None when the
    views show no uniform background (no hull).
    """
    probe = FastField(dataclasses.replace(config, resolutions=(2,)))
    # the object is in (nearly) every camera's frustum; what only a few cameras see close up
    # cannot be carved by the others and would stretch the box
    if carve_occupancy(probe, images, poses, intrinsics, background,
                       min_views=max(1, len(poses) // 2), alpha=alpha) is None:
        return None
    cells = torch.nonzero(probe.occupancy)
    if cells.numel() == 0:
        return None
    G = config.occupancy_resolution
    lo = ((cells.min(0).values - margin_cells).float() / G * 2.0 - 1.0).clamp(-1.0, 1.0)
    hi = ((cells.max(0).values + 1 + margin_cells).float() / G * 2.0 - 1.0).clamp(-1.0, 1.0)
    half = torch.tensor(config.half_extent)
    center = torch.tensor(config.center) + half * (lo + hi) / 2.0
    radius = half * (hi - lo) / 2.0
    return dataclasses.replace(config, center=tuple(float(c) for c in center),
                               radius=tuple(float(r) for r in radius))

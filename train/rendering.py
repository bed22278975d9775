"""Volume rendering (handout §2.4), batching (§2.3) and one forward pass per image (§2.5)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from export.format.conventions import LAST_DELTA
from train.encoding import positional_encoding
from train.rays import get_rays
from train.scene_model import sample_along_rays, warp_rays

DEFAULT_CHUNK = 2**15


@dataclass
class RenderResult:
    """Everything compositing computes, so tests and the viewer's maps use the same numbers."""

    rgb: torch.Tensor  # [..., 3] composited colour
    depth: torch.Tensor  # [...] expected depth Σ w_i t_i
    opacity: torch.Tensor  # [...] accumulated opacity Σ w_i
    weights: torch.Tensor  # [..., N] w_i = T_i α_i
    transmittance: torch.Tensor  # [..., N] T_i (exclusive)
    alpha: torch.Tensor  # [..., N] α_i = 1 − exp(−σ_i δ_i)


def volumetric_rendering(
    rgb: torch.Tensor, sigma: torch.Tensor, depths: torch.Tensor
) -> RenderResult:
    """Composite samples along each ray.

    rgb: [..., N, 3] sample colours. sigma: [..., N] raw density (ReLU is applied here).
    depths: [..., N] sample depths t_i (increasing along each ray).
    """
    sigma = torch.relu(sigma)
    # δ_N = 1e9: the last sample absorbs whatever the ray has left.
    deltas = torch.cat(
        (depths[..., 1:] - depths[..., :-1], torch.full_like(depths[..., :1], LAST_DELTA)),
        dim=-1,
    )
    survival = torch.exp(-sigma * deltas)  # 1 − α_i
    alpha = 1.0 - survival
    # exclusive product: T_1 = 1, T_i = Π_{j<i} (1 − α_j)
    transmittance = torch.cumprod(
        torch.cat((torch.ones_like(survival[..., :1]), survival[..., :-1]), dim=-1), dim=-1
    )
    weights = transmittance * alpha
    return RenderResult(
        rgb=(weights.unsqueeze(-1) * rgb).sum(dim=-2),
        depth=(weights * depths).sum(dim=-1),
        opacity=weights.sum(dim=-1),
        weights=weights,
        transmittance=transmittance,
        alpha=alpha,
    )


def get_chunks(inputs: torch.Tensor, chunksize: int = DEFAULT_CHUNK) -> list[torch.Tensor]:
    """Split [n, ...] into consecutive chunks of at most `chunksize` rows (last one may be short)."""
    if chunksize < 1:
        raise ValueError(f"chunksize must be >= 1, got {chunksize}")
    return [inputs[i : i + chunksize] for i in range(0, inputs.shape[0], chunksize)]


def get_batch(
    ray_points: torch.Tensor,
    ray_directions: torch.Tensor,
    num_x_frequencies: int,
    num_d_frequencies: int,
    chunksize: int = DEFAULT_CHUNK,
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Prepare network inputs for every sample of an image.

    ray_points: [H, W, N, 3]; ray_directions: [H, W, 3] (any length).
    Directions are normalised, repeated for every sample of their ray, flattened and encoded;
    points are flattened and encoded. Returns two lists of chunks:
    [≤chunksize, 3(1+2Lx)] and [≤chunksize, 3(1+2Ld)].
    """
    unit = ray_directions / torch.linalg.vector_norm(ray_directions, dim=-1, keepdim=True)
    unit = unit.unsqueeze(-2).expand(*ray_points.shape)
    points_flat = ray_points.reshape(-1, 3)
    dirs_flat = unit.reshape(-1, 3)
    return (
        get_chunks(positional_encoding(points_flat, num_x_frequencies), chunksize),
        get_chunks(positional_encoding(dirs_flat, num_d_frequencies), chunksize),
    )


def one_forward_pass(
    H: int,
    W: int,
    intrinsics: torch.Tensor,
    pose: torch.Tensor,
    near: float,
    far: float,
    n_samples: int,
    model: torch.nn.Module,
    num_x_frequencies: int | None = None,
    num_d_frequencies: int | None = None,
    chunksize: int = DEFAULT_CHUNK,
    perturb: bool = False,
    scene_model=None,
) -> RenderResult:
    """Render one H×W view: rays -> stratified samples -> chunked MLP -> compositing.

    intrinsics: [3, 3]; pose: [4, 4] camera-to-world. `model(encoded_points, encoded_dirs)`
    returns (rgb [n, 3], sigma [n]). Frequencies default to `model.config`'s.
    Returns a RenderResult with rgb [H, W, 3], depth and opacity [H, W]. Wrap the call in
    `torch.no_grad()` to render without building a graph. scene_model: the rays are warped
    before sampling (`train.scene_model.warp_rays`; near, far then the warped space's), the
    network seeing the world directions.
    """
    config = getattr(model, "config", None)
    num_x_frequencies = config.pos_frequencies if num_x_frequencies is None else num_x_frequencies
    num_d_frequencies = config.dir_frequencies if num_d_frequencies is None else num_d_frequencies
    ray_origins, ray_directions = get_rays(H, W, intrinsics, pose)
    ray_origins, ray_directions, view_directions = warp_rays(scene_model, ray_origins,
                                                             ray_directions)
    ray_points, depths, _ = sample_along_rays(
        scene_model, ray_origins, ray_directions, near, far, n_samples, perturb=perturb
    )
    point_chunks, dir_chunks = get_batch(
        ray_points, view_directions, num_x_frequencies, num_d_frequencies, chunksize
    )
    rgb_chunks, sigma_chunks = [], []
    for points, dirs in zip(point_chunks, dir_chunks):
        rgb, sigma = model(points, dirs)
        rgb_chunks.append(rgb)
        sigma_chunks.append(sigma.reshape(-1))
    rgb = torch.cat(rgb_chunks).reshape(H, W, n_samples, 3)
    sigma = torch.cat(sigma_chunks).reshape(H, W, n_samples)
    return volumetric_rendering(rgb, sigma, depths)

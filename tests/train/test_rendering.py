import math

import pytest
import torch

from train.models import NerfConfig, NerfMLP
from train.rendering import (
    get_batch,
    get_chunks,
    one_forward_pass,
    volumetric_rendering,
)


def loop_reference(rgb, sigma, depths):
    """Plain Python loops over rays and samples: the formula written out, O(N²) per ray."""
    rays_rgb, rays_depth, rays_opacity = [], [], []
    for r in range(sigma.shape[0]):
        n = sigma.shape[1]
        colour, depth, opacity = [0.0, 0.0, 0.0], 0.0, 0.0
        for i in range(n):
            delta = (depths[r, i + 1] - depths[r, i]).item() if i + 1 < n else 1e9
            s = max(sigma[r, i].item(), 0.0)
            # T_i = exp(−Σ_{j<i} σ_j δ_j)
            optical = 0.0
            for j in range(i):
                dj = (depths[r, j + 1] - depths[r, j]).item()
                optical += max(sigma[r, j].item(), 0.0) * dj
            weight = math.exp(-optical) * (1.0 - math.exp(-s * delta))
            for c in range(3):
                colour[c] += weight * rgb[r, i, c].item()
            depth += weight * depths[r, i].item()
            opacity += weight
        rays_rgb.append(colour)
        rays_depth.append(depth)
        rays_opacity.append(opacity)
    return (torch.tensor(rays_rgb, dtype=torch.float64), torch.tensor(rays_depth, dtype=torch.float64),
            torch.tensor(rays_opacity, dtype=torch.float64))


@pytest.mark.parametrize("n_samples", [1, 2, 9, 32])
def test_matches_loop_reference(n_samples):
    g = torch.Generator().manual_seed(n_samples)
    rgb = torch.rand(12, n_samples, 3, generator=g, dtype=torch.float64)
    sigma = torch.randn(12, n_samples, generator=g, dtype=torch.float64) * 3
    depths = torch.sort(torch.rand(12, n_samples, generator=g, dtype=torch.float64) * 4 + 1).values
    result = volumetric_rendering(rgb, sigma, depths)
    ref_rgb, ref_depth, ref_opacity = loop_reference(rgb, sigma, depths)
    torch.testing.assert_close(result.rgb, ref_rgb, atol=1e-6, rtol=0)
    torch.testing.assert_close(result.depth, ref_depth, atol=1e-6, rtol=0)
    torch.testing.assert_close(result.opacity, ref_opacity, atol=1e-6, rtol=0)


def test_intermediates_are_consistent():
    rgb = torch.rand(5, 8, 3)
    sigma = torch.rand(5, 8) * 4
    depths = torch.linspace(1, 2, 8).expand(5, 8)
    r = volumetric_rendering(rgb, sigma, depths)
    torch.testing.assert_close(r.weights, r.transmittance * r.alpha, atol=1e-7, rtol=0)
    torch.testing.assert_close(r.transmittance[:, 0], torch.ones(5), atol=0, rtol=0)
    torch.testing.assert_close(r.opacity, r.weights.sum(-1), atol=1e-7, rtol=0)


def test_one_opaque_sample_returns_its_colour():
    rgb = torch.tensor([[[0.1, 0.2, 0.3], [0.9, 0.5, 0.25], [0.0, 1.0, 0.0]]])
    sigma = torch.tensor([[0.0, 1e4, 0.0]])  # only the middle sample is (very) dense
    depths = torch.tensor([[1.0, 1.5, 2.0]])
    r = volumetric_rendering(rgb, sigma, depths)
    torch.testing.assert_close(r.rgb[0], rgb[0, 1], atol=1e-6, rtol=0)
    torch.testing.assert_close(r.depth[0], torch.tensor(1.5), atol=1e-6, rtol=0)
    torch.testing.assert_close(r.opacity[0], torch.tensor(1.0), atol=1e-6, rtol=0)


def test_zero_density_is_black_and_transparent():
    r = volumetric_rendering(torch.rand(4, 16, 3), torch.zeros(4, 16),
                             torch.linspace(0.5, 2, 16).expand(4, 16))
    assert torch.equal(r.rgb, torch.zeros(4, 3)) and torch.equal(r.opacity, torch.zeros(4))


def test_negative_density_acts_as_zero():
    r = volumetric_rendering(torch.rand(4, 16, 3), -torch.rand(4, 16) * 10,
                             torch.linspace(0.5, 2, 16).expand(4, 16))
    assert torch.equal(r.opacity, torch.zeros(4))


def test_huge_density_stays_finite():
    r = volumetric_rendering(torch.rand(3, 8, 3), torch.full((3, 8), 1e30),
                             torch.linspace(1, 2, 8).expand(3, 8))
    assert torch.isfinite(r.rgb).all() and torch.isfinite(r.depth).all()
    torch.testing.assert_close(r.opacity, torch.ones(3), atol=1e-6, rtol=0)


def test_single_sample_takes_the_last_delta():
    # N = 1: δ_1 = 1e9, so any positive σ makes the sample opaque
    r = volumetric_rendering(torch.tensor([[[0.2, 0.4, 0.6]]]), torch.tensor([[1e-3]]),
                             torch.tensor([[1.0]]))
    torch.testing.assert_close(r.rgb, torch.tensor([[0.2, 0.4, 0.6]]), atol=1e-6, rtol=0)


def test_image_batch_shape():
    r = volumetric_rendering(torch.rand(6, 7, 10, 3), torch.rand(6, 7, 10),
                             torch.linspace(1, 2, 10).expand(6, 7, 10))
    assert r.rgb.shape == (6, 7, 3) and r.depth.shape == (6, 7) and r.weights.shape == (6, 7, 10)


def test_get_chunks_sizes():
    chunks = get_chunks(torch.arange(10).reshape(10, 1), 4)
    assert [len(c) for c in chunks] == [4, 4, 2]
    assert torch.equal(torch.cat(chunks), torch.arange(10).reshape(10, 1))


def test_get_batch_shapes_and_unit_directions():
    points = torch.rand(4, 5, 6, 3)
    dirs = torch.randn(4, 5, 3) * 3
    point_chunks, dir_chunks = get_batch(points, dirs, 10, 4, chunksize=50)
    assert sum(len(c) for c in point_chunks) == 4 * 5 * 6
    assert [c.shape[1] for c in point_chunks] == [63] * len(point_chunks)
    assert [c.shape[1] for c in dir_chunks] == [27] * len(dir_chunks)
    flat = torch.cat(dir_chunks)
    # the first 3 columns of γ(d) are the unit direction, repeated for each of the 6 samples
    torch.testing.assert_close(flat[:, :3].norm(dim=-1), torch.ones(120), atol=1e-6, rtol=0)
    torch.testing.assert_close(flat[:6, :3], (dirs[0, 0] / dirs[0, 0].norm()).expand(6, 3),
                               atol=1e-6, rtol=0)
    torch.testing.assert_close(torch.cat(point_chunks)[:, :3], points.reshape(-1, 3), atol=0, rtol=0)


def test_one_forward_pass_chunking_does_not_change_the_image():
    torch.manual_seed(0)
    model = NerfMLP(NerfConfig(width=32, color_width=16))
    K = torch.tensor([[20.0, 0, 6], [0, 20.0, 5], [0, 0, 1]])
    pose = torch.eye(4)
    pose[2, 3] = -1.3
    with torch.no_grad():
        a = one_forward_pass(10, 12, K, pose, 0.667, 2.0, 16, model, chunksize=2**15)
        b = one_forward_pass(10, 12, K, pose, 0.667, 2.0, 16, model, chunksize=77)
    assert a.rgb.shape == (10, 12, 3) and a.depth.shape == (10, 12)
    torch.testing.assert_close(a.rgb, b.rgb, atol=1e-6, rtol=0)

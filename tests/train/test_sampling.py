import pytest
import torch

from train.sampling import stratified_sampling


def test_handout_formula_exactly():
    origins = torch.zeros(2, 3, 3)
    dirs = torch.tensor([0.0, 0.0, 2.0]).expand(2, 3, 3)
    points, depths = stratified_sampling(origins, dirs, near=1.0, far=3.0, n_samples=4)
    # t_i = near + (i − 1)/N (far − near) = 1, 1.5, 2, 2.5
    expected = torch.tensor([1.0, 1.5, 2.0, 2.5])
    assert points.shape == (2, 3, 4, 3) and depths.shape == (2, 3, 4)
    torch.testing.assert_close(depths[1, 2], expected, atol=0, rtol=0)
    # the point is o + t·d with the un-normalised d
    torch.testing.assert_close(points[0, 0, :, 2], 2.0 * expected, atol=0, rtol=0)


def test_offset_origin():
    origins = torch.tensor([1.0, -1.0, 0.5]).expand(1, 1, 3)
    dirs = torch.tensor([1.0, 0.0, 0.0]).expand(1, 1, 3)
    points, depths = stratified_sampling(origins, dirs, 0.667, 2.0, 64)
    torch.testing.assert_close(points[0, 0, :, 0], 1.0 + depths[0, 0], atol=1e-7, rtol=0)
    torch.testing.assert_close(depths[0, 0, -1], torch.tensor(0.667 + 63 / 64 * (2 - 0.667)),
                               atol=1e-6, rtol=0)


def test_perturbed_samples_stay_in_their_bins():
    origins, dirs = torch.zeros(50, 3), torch.ones(50, 3)
    g = torch.Generator().manual_seed(0)
    _, depths = stratified_sampling(origins, dirs, 2.0, 6.0, 8, perturb=True, generator=g)
    lower = 2.0 + torch.arange(8) * 0.5
    assert ((depths >= lower) & (depths < lower + 0.5)).all()
    assert not torch.allclose(depths, lower.expand(50, 8))


def test_bad_sample_count():
    with pytest.raises(ValueError):
        stratified_sampling(torch.zeros(1, 3), torch.ones(1, 3), 0.0, 1.0, 0)

"""The scene models' two homes (train/scene_model.py, export/format/scene_model.py) agree, the
NDC warp does what its docstring says, and the fast field's forward-scene pieces (distortion
loss, per-axis grids, the warped box) hold against brute force."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from export.format.errors import UserError
from export.format.scene_model import (FORWARD, OBJECT, SceneModel, forward_normalisation,
                                       forward_scene_model)
from train.fast import (CELLS_PER_SAMPLE, PIXELS_PER_CELL, FastConfig, FastField, box_resolutions,
                        distortion_loss, render_rays)
from train.rays import get_rays
from train.scene_model import warp_rays, warped_box

FORWARD_MODEL = SceneModel(FORWARD, (1.6, 2.1), 1.3)
"""A near plane other than 1, so that a formula that forgets n shows."""


def forward_rays(n: int = 500, seed: int = 0):
    """World rays from cameras near the origin looking roughly down +z."""
    rng = np.random.default_rng(seed)
    origins = rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32)
    directions = np.column_stack((rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n),
                                  rng.uniform(0.8, 1.2, n))).astype(np.float32)
    return origins, directions


def test_numpy_and_torch_warps_agree():
    origins, directions = forward_rays()
    o, d, v = FORWARD_MODEL.warp_rays(origins, directions)
    to, td, tv = warp_rays(FORWARD_MODEL, torch.tensor(origins), torch.tensor(directions))
    np.testing.assert_allclose(to.numpy(), o, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(td.numpy(), d, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(tv.numpy(), directions)  # the network sees world directions
    np.testing.assert_array_equal(v, directions)


def test_object_model_is_the_identity():
    origins, directions = forward_rays(20)
    for model in (SceneModel(), None):
        o, d, v = warp_rays(model, torch.tensor(origins), torch.tensor(directions))
        assert torch.equal(o, torch.tensor(origins)) and torch.equal(d, v)
    o, d, v = SceneModel(OBJECT).warp_rays(origins, directions)
    assert np.array_equal(o, origins) and np.array_equal(d, directions)


def test_a_world_ray_is_the_straight_ndc_line_linear_in_disparity():
    """World points of a ray at depths z (beyond the near plane) warp onto o' + t·d' with
    t = 1 − n/z: sampling t uniformly is sampling disparity uniformly; t → 1 is infinity."""
    origins, directions = forward_rays(50)
    o, d, _ = FORWARD_MODEL.warp_rays(origins, directions)
    for z in (1.3, 1.5, 4.0, 50.0, 1e4):
        s = (z - origins[:, 2]) / directions[:, 2]
        world = origins + s[:, None] * directions
        t = 1.0 - FORWARD_MODEL.near_plane / z
        np.testing.assert_allclose(FORWARD_MODEL.warp_points(world), o + t * d, rtol=1e-5,
                                   atol=1e-5)
    np.testing.assert_allclose(o[:, 2], -1.0)  # every ray starts on the near plane
    np.testing.assert_allclose(FORWARD_MODEL.warp_points(o * 0 + [0, 0, 1.3])[:, 2], -1.0)


def test_unwarp_inverts_warp():
    rng = np.random.default_rng(1)
    points = np.column_stack((rng.uniform(-3, 3, 100), rng.uniform(-3, 3, 100),
                              rng.uniform(1.0, 100.0, 100)))
    back = FORWARD_MODEL.unwarp_points(FORWARD_MODEL.warp_points(points))
    np.testing.assert_allclose(back, points, rtol=1e-9)


def test_the_dict_round_trips_and_bad_ones_are_named():
    assert SceneModel.from_dict(FORWARD_MODEL.to_dict()) == FORWARD_MODEL
    assert SceneModel.from_dict(None) == SceneModel()
    with pytest.raises(UserError, match="model.onnx: bad 'scene_model'"):
        SceneModel.from_dict({"kind": "warp drive"}, "model.onnx")
    with pytest.raises(UserError, match="positive"):
        SceneModel.from_dict({"kind": FORWARD, "ndc_scale": [1, -1], "near_plane": 1})


def test_forward_scene_model_of_a_camera():
    K = np.array([[100.0, 0, 49.5], [0, 110.0, 39.5], [0, 0, 1]])
    model = forward_scene_model(K, 80, 100)
    assert model.ndc_scale == (2.0, 2.75)
    # the image's corners (pixel edges) sit at x' = ±1, y' = ±1 for the reference camera
    o, d, _ = model.warp_rays(np.zeros((2, 3)), np.array([[-50 / 100, -40 / 110, 1.0],
                                                          [50 / 100, 40 / 110, 1.0]]))
    np.testing.assert_allclose(o[:, :2], [[-1, -1], [1, 1]], atol=1e-6)


def test_forward_normalisation_is_a_similarity():
    rng = np.random.default_rng(2)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, 3] = rng.normal(size=(5, 3))
    T, scale = forward_normalisation(poses, [2.0, 3.0, 4.0, 2.5, 5.0])
    assert scale == pytest.approx(1.0 / (0.75 * 2.0))
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, scale ** 2 * np.eye(3), atol=1e-9)
    with pytest.raises(UserError, match="positive near"):
        forward_normalisation(poses, [0.0, 1.0, 1.0, 1.0, 1.0])


def test_distortion_loss_matches_the_double_sum():
    rng = np.random.default_rng(3)
    counts = [5, 1, 7, 3]
    ray_index = torch.tensor(np.repeat(np.arange(4), counts))
    t = torch.tensor(np.concatenate([np.sort(rng.uniform(0, 1, c)) for c in counts]),
                     dtype=torch.float32)
    weights = torch.tensor(rng.uniform(0, 0.3, sum(counts)), dtype=torch.float32)
    bin_width = 0.05
    expected = 0.0
    for r in range(4):
        w, s = weights[ray_index == r].double(), t[ray_index == r].double()
        expected += float((w[:, None] * w[None, :] * (s[:, None] - s[None, :]).abs()).sum()
                          + (w * w).sum() * bin_width / 3)
    got = float(distortion_loss(weights, t, bin_width, ray_index, 4))
    assert got == pytest.approx(expected / 4, rel=1e-5)
    # one sample with all the weight: only its own interval counts
    one = distortion_loss(torch.tensor([1.0]), torch.tensor([0.5]), 0.3, torch.tensor([0]), 1)
    assert float(one) == pytest.approx(0.1, rel=1e-6)


def test_render_rays_reports_distortion_only_when_asked():
    torch.manual_seed(0)
    field = FastField(FastConfig(resolutions=(4, (6, 5, 3)), radius=(1.0, 1.0, 1.0)))
    with torch.no_grad():
        for grid in field.grids:
            grid.normal_()
    origins = torch.zeros(8, 3) - torch.tensor([0, 0, 1.0])
    directions = torch.randn(8, 3) * 0.1 + torch.tensor([0, 0, 2.0])
    losses = {}
    with_loss = render_rays(field, origins, directions, 0.0, 1.0, 16, losses=losses)
    plain = render_rays(field, origins, directions, 0.0, 1.0, 16)
    assert float(losses["distortion"].detach()) > 0
    torch.testing.assert_close(with_loss.rgb, plain.rgb, rtol=0, atol=0)


def test_per_axis_grids_have_their_shapes_and_box_resolutions_follow_pixels():
    field = FastField(FastConfig(resolutions=(4, (6, 5, 3))))
    assert [tuple(g.shape[2:]) for g in field.grid_views()] == [(4, 4, 4), (3, 5, 6)]  # (z, y, x)
    assert float(field.total_variation(64).detach()) >= 0
    levels = box_resolutions((1.5, 1.25, 1.0), 80, 100, 32, levels=3)
    assert levels[0] == (16, 16, 16)
    finest = (round(100 * 1.5 / PIXELS_PER_CELL), round(80 * 1.25 / PIXELS_PER_CELL),
              round(32 * 1.0 * CELLS_PER_SAMPLE))
    assert levels[-1] == finest
    assert levels[1] == tuple(round(16 * (f / 16) ** 0.5) for f in finest)


def test_warped_box_holds_every_sample_of_the_views():
    K = torch.tensor([[20.0, 0, 9.5], [0, 20.0, 7.5], [0, 0, 1]])
    poses = np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))
    poses[:, 0, 3] = [-0.2, 0.0, 0.3]
    model = forward_scene_model(K.numpy(), 16, 20)
    center, half = warped_box(model, poses, np.stack([K.numpy()] * 3), 16, 20, 0.0, 1.0)
    for pose in poses:
        o, d = get_rays(16, 20, K, torch.tensor(pose))
        o, d, _ = warp_rays(model, o.reshape(-1, 3), d.reshape(-1, 3))
        for t in np.linspace(0, 1, 9):
            p = (o + float(t) * d).numpy()
            assert (np.abs(p - np.array(center)) <= np.array(half) + 1e-6).all()
    assert half[2] == pytest.approx(1.02)  # z' from −1 to 1, grown by the margin

import numpy as np
import pytest
import torch

from export.format.errors import UserError
from export.format.posefile import write_posed_npz
from train.checkpoint import save_checkpoint
from train.data import load_scene
from train.fast import FastConfig, FastField, render_rays
from train.fit_scene import render_config_for
from train.hull import carve_occupancy
from train.models import NerfConfig, NerfMLP
from train.presets import ScenePreset
from train.rays import get_rays
from train.render import render_poses_file, render_view
from train.rendering import RenderResult, one_forward_pass

NEAR, FAR = 0.667, 2.0


@pytest.fixture(scope="module")
def scene12():
    return load_scene("procedural", size=12)


def _fast_field(scene):
    torch.manual_seed(0)
    center, radius = scene.scene_bounds()
    field = FastField(FastConfig(center=tuple(center), radius=radius, resolutions=(8, 12),
                                 hidden=16, occupancy_resolution=16))
    with torch.no_grad():
        for grid in field.grids:
            grid.normal_(0.0, 1.0)
    carve_occupancy(field, scene.images, scene.poses, scene.intrinsics)
    return field


def test_the_mlp_renders_through_one_forward_pass(scene12):
    torch.manual_seed(0)
    model = NerfMLP(NerfConfig(width=16, color_width=8))
    view = render_view(model, scene12.poses[0], scene12.intrinsics, 12, 12, NEAR, FAR, 8)
    expected = one_forward_pass(12, 12, torch.as_tensor(scene12.intrinsics),
                                torch.as_tensor(scene12.poses[0]), NEAR, FAR, 8, model.eval())
    for name in RenderResult.__dataclass_fields__:
        torch.testing.assert_close(getattr(view, name), getattr(expected, name), atol=0, rtol=0)
    assert view.rgb.shape == (12, 12, 3) and view.weights.shape == (12, 12, 8)


def test_the_fast_field_renders_every_ray_in_chunks(scene12):
    """Chunks of rays give the image that all rays at once give (atol 1e-6), as [H, W, ...]."""
    field = _fast_field(scene12)
    view = render_view(field, scene12.poses[1], scene12.intrinsics, 12, 10, NEAR, FAR, 16,
                       chunk=16 * 7)  # 7 rays per chunk: 120 rays do not divide evenly
    origins, directions = get_rays(12, 10, torch.as_tensor(scene12.intrinsics),
                                   torch.as_tensor(scene12.poses[1]))
    whole = render_rays(field, origins.reshape(-1, 3), directions.reshape(-1, 3), NEAR, FAR, 16)
    assert view.rgb.shape == (12, 10, 3) and view.alpha.shape == (12, 10, 16)
    assert 0.0 < float(view.opacity.max())  # not an empty image
    for name in RenderResult.__dataclass_fields__:
        torch.testing.assert_close(getattr(view, name).reshape(getattr(whole, name).shape),
                                   getattr(whole, name), atol=1e-6, rtol=0)


def test_render_poses_file_writes_renders_and_scores(scene12, tmp_path):
    """A poses file with images gets rendered at their size and scored per view; the output
    holds float32 images, depth and opacity for every pose."""
    field = _fast_field(scene12)
    preset = ScenePreset(name="t", model=field.config, n_samples=16, rays_per_batch=64)
    render_config = render_config_for(scene12, preset, np.arange(2, 12), np.arange(2))
    save_checkpoint(tmp_path / "c.pt", kind="fast", model=field, render_config=render_config,
                    iteration=0)
    poses_file = write_posed_npz(tmp_path / "p.npz", scene12.images[:3], scene12.poses[:3],
                                 scene12.intrinsics)
    result = render_poses_file(tmp_path / "c.pt", poses_file, tmp_path / "out.npz",
                               progress=False)
    assert result["images"].shape == (3, 12, 12, 3) and result["images"].dtype == np.float32
    assert result["depth"].shape == result["opacity"].shape == (3, 12, 12)
    assert len(result["psnr"]) == 3 and all(np.isfinite(result["psnr"]))
    reference = render_view(field, scene12.poses[2], scene12.intrinsics, 12, 12, NEAR, FAR, 16)
    np.testing.assert_allclose(result["images"][2], reference.rgb.numpy(), atol=1e-6, rtol=0)
    with np.load(tmp_path / "out.npz") as written:
        np.testing.assert_array_equal(written["images"], result["images"])
    with pytest.raises(UserError, match="must end in .npz"):
        render_poses_file(tmp_path / "c.pt", poses_file, tmp_path / "out.png", progress=False)


def test_an_unwritable_output_fails_before_the_checkpoint_is_even_read(tmp_path):
    (tmp_path / "out.npz").mkdir()
    with pytest.raises(UserError, match="is a folder"):
        render_poses_file(tmp_path / "absent.pt", tmp_path / "p.npz", tmp_path / "out.npz")
    with pytest.raises(UserError, match="does not exist"):
        render_poses_file(tmp_path / "absent.pt", tmp_path / "p.npz", tmp_path / "x" / "o.npz")


def test_maps_only_keeps_the_pixels_maps_and_drops_the_samples(scene12):
    """maps_only (what evaluations need): the same rgb, depth and opacity to the bit, without
    the [H, W, N] per-sample fields (a 1000×664 view at 256 samples held 2 GB of them)."""
    field = _fast_field(scene12)
    full = render_view(field, scene12.poses[1], scene12.intrinsics, 12, 10, NEAR, FAR, 16,
                       chunk=16 * 7)
    maps = render_view(field, scene12.poses[1], scene12.intrinsics, 12, 10, NEAR, FAR, 16,
                       chunk=16 * 7, maps_only=True)
    for name in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(getattr(maps, name), getattr(full, name), atol=0, rtol=0)
    for name in ("weights", "transmittance", "alpha"):
        assert getattr(maps, name).numel() == 0, name
    mlp = NerfMLP(NerfConfig(width=16, color_width=8))
    maps = render_view(mlp, scene12.poses[0], scene12.intrinsics, 12, 12, NEAR, FAR, 8,
                       maps_only=True)
    assert maps.rgb.shape == (12, 12, 3) and maps.weights.numel() == 0

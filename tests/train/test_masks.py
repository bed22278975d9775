"""train/masks.py: masks found by view name (plain, nerfstudio's mask_<stem>, sub-folders),
read as greyscale / first channel / alpha, box-resized to the views, and composited."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from export.format.errors import UserError
from train.masks import apply_masks, mask_path, read_mask
from train.scene import Scene

H, W = 4, 6
BACKGROUND = (0.2, 0.4, 0.6)
COLOURS = np.array([[0.9, 0.5, 0.1], [0.0, 1.0, 0.5], [0.3, 0.3, 0.3]], np.float32)


def make_scene(alpha=None) -> Scene:
    images = np.broadcast_to(COLOURS[:, None, None, :], (3, H, W, 3)).copy()
    return Scene(images=images, poses=np.tile(np.eye(4, dtype=np.float32), (3, 1, 1)),
                 intrinsics=np.eye(3, dtype=np.float32), near=1.0, far=2.0, name="test",
                 background=BACKGROUND, alpha=alpha, names=["a", "b", "sub/c"])


def write_masks(folder: Path) -> np.ndarray:
    """a.png (greyscale), mask_b.png (nerfstudio's, twice the size), sub/c.png (RGBA: its
    alpha); returns the [3, H, W] masks the views should get."""
    (folder / "sub").mkdir(parents=True)
    grey = (np.arange(H * W).reshape(H, W) * 10).astype(np.uint8)  # 0, 10, ..., 230
    Image.fromarray(grey, mode="L").save(folder / "a.png")
    # each 2×2 block holds (row + col) % 5 white pixels of 4: the box filter gives that / 4
    counts = (np.arange(H)[:, None] + np.arange(W)[None, :]) % 5
    big = np.zeros((2 * H, 2 * W), np.uint8)
    for r in range(H):
        for c in range(W):
            big[2 * r:2 * r + 2, 2 * c:2 * c + 2].flat[:min(counts[r, c], 4)] = 255
    Image.fromarray(big, mode="L").save(folder / "mask_b.png")
    rgba = np.zeros((H, W, 4), np.uint8)
    rgba[..., 3] = 255 - grey  # black everywhere: only the alpha says anything
    Image.fromarray(rgba, mode="RGBA").save(folder / "sub" / "c.png")
    return np.stack([grey / 255, np.minimum(counts, 4) / 4, (255 - grey) / 255])


def test_masks_composite_the_views_and_become_alpha(tmp_path):
    expected = write_masks(tmp_path / "masks")
    scene = apply_masks(make_scene(), tmp_path / "masks")
    np.testing.assert_allclose(scene.alpha, expected, atol=1e-6)
    # hand-worked: view 0's pixel (0, 1) has m = 10/255 over colour 0.9 and background 0.2
    assert scene.images[0, 0, 1, 0] == pytest.approx(0.9 * 10 / 255 + 0.2 * 245 / 255, abs=1e-6)
    m = expected[..., None]
    np.testing.assert_allclose(scene.images, COLOURS[:, None, None] * m
                               + (1 - m) * np.array(BACKGROUND), atol=1e-6)
    assert scene.images.dtype == np.float32 and scene.alpha.dtype == np.float32
    assert scene.alpha.shape == (3, H, W)


def test_a_scene_with_alpha_multiplies_it(tmp_path):
    expected = write_masks(tmp_path / "masks")
    before = np.full((3, H, W), 0.5, np.float32)
    scene = apply_masks(make_scene(alpha=before), tmp_path / "masks", ["a", "b", "sub/c"])
    np.testing.assert_allclose(scene.alpha, 0.5 * expected, atol=1e-6)


def test_which_channel_is_the_mask(tmp_path):
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0], rgb[..., 1] = 200, 50
    Image.fromarray(rgb).save(tmp_path / "rgb.png")
    np.testing.assert_allclose(read_mask(tmp_path / "rgb.png"), 200 / 255, atol=1e-6)
    opaque = np.concatenate([rgb, np.full((H, W, 1), 255, np.uint8)], axis=-1)
    Image.fromarray(opaque, mode="RGBA").save(tmp_path / "opaque.png")
    np.testing.assert_allclose(read_mask(tmp_path / "opaque.png"), 200 / 255, atol=1e-6)


def test_mask_names(tmp_path):
    for name in ("x.jpg", "mask_y.png", "IMG_1.JPG.png", "z.png", "mask_z.png", "w.jpg",
                 "w.png"):
        Image.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / name)
    assert mask_path(tmp_path, "x") == tmp_path / "x.jpg"
    assert mask_path(tmp_path, "y") == tmp_path / "mask_y.png"
    assert mask_path(tmp_path, "IMG_1.JPG") == tmp_path / "IMG_1.JPG.png"  # COLMAP's naming
    assert mask_path(tmp_path, "z.jpg") == tmp_path / "z.png"  # the stem of a full name
    assert mask_path(tmp_path, "z") == tmp_path / "z.png"  # the plain name first
    assert mask_path(tmp_path, "w") == tmp_path / "w.png"  # .png before .jpg


def test_missing_mask_names_the_view_and_the_folder(tmp_path):
    write_masks(tmp_path / "masks")
    (tmp_path / "masks" / "mask_b.png").unlink()
    with pytest.raises(UserError, match=r"masks: no mask for view b \(looked for b\.png"):
        apply_masks(make_scene(), tmp_path / "masks")
    with pytest.raises(UserError, match="nowhere: no such folder"):
        apply_masks(make_scene(), tmp_path / "nowhere")
    with pytest.raises(UserError, match="2 names for the 3 views"):
        apply_masks(make_scene(), tmp_path / "masks", ["a", "b"])


def test_a_mask_of_another_shape_is_refused(tmp_path):
    write_masks(tmp_path / "masks")
    Image.fromarray(np.zeros((H, 2 * W), np.uint8)).save(tmp_path / "masks" / "a.png")
    with pytest.raises(UserError, match=r"a\.png: a 12x4 mask for 6x4 views"):
        apply_masks(make_scene(), tmp_path / "masks")

"""train/data.py: every loader, the validation of bad inputs, resizing, saving, view splits."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from export.format.errors import UserError
from train.data import (COURSE_FAR, COURSE_NEAR, load_scene, resize_images, save_course_npz,
                        split_views)
from train.procedural import orbit_pose
from train.rays import get_rays

GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV <-> OpenGL camera axes (its own inverse)
REPO_ROOT = Path(__file__).resolve().parents[2]


def _cv_poses(n: int, radius: float = 1.344) -> np.ndarray:
    """[n, 4, 4] float32 OpenCV cameras around the origin."""
    return np.stack([orbit_pose(40.0 * i, 15.0 + 10.0 * i, radius) for i in range(n)]).astype(
        np.float32)


def _course_npz(path: Path, images: np.ndarray, poses=None, **extra) -> Path:
    poses = _cv_poses(len(images)) if poses is None else poses
    intrinsics = np.array([[10.0, 0, 2.0], [0, 10.0, 2.0], [0, 0, 1]], np.float32)
    np.savez(path, images=images, poses=poses, intrinsics=intrinsics, **extra)
    return path


def _blender_folder(folder: Path, rgba: np.ndarray, names: list[str], angle: float = 0.69,
                    radius: float = 4.0) -> Path:
    """Write rgba uint8 [n, H, W, 4] as PNGs listed (in `names` order) in transforms_train.json."""
    (folder / "train").mkdir(parents=True)
    gl_poses = _cv_poses(len(rgba), radius).astype(np.float64) @ GL_FLIP
    frames = []
    for name, image, pose in zip(names, rgba, gl_poses):
        Image.fromarray(image, mode="RGBA").save(folder / "train" / f"{name}.png")
        frames.append({"file_path": f"./train/{name}", "rotation": 0.0,
                       "transform_matrix": pose.tolist()})
    (folder / "transforms_train.json").write_text(
        json.dumps({"camera_angle_x": angle, "frames": frames}))
    return folder


# ---------------------------------------------------------------------------------------------
# course npz


def test_course_npz_float_is_read_as_written(tmp_path):
    images = np.random.default_rng(0).random((3, 4, 4, 3), dtype=np.float32)
    scene = load_scene(_course_npz(tmp_path / "c.npz", images))
    np.testing.assert_array_equal(scene.images, images)
    np.testing.assert_allclose(scene.poses, _cv_poses(3), atol=0)
    assert scene.images.dtype == scene.poses.dtype == scene.intrinsics.dtype == np.float32
    assert (scene.near, scene.far) == (COURSE_NEAR, COURSE_FAR)  # defaults when keys are absent
    assert (scene.H, scene.W, scene.n_views) == (4, 4, 3)
    assert scene.background == (0.0, 0.0, 0.0) and scene.name.endswith("c.npz")


def test_course_npz_uint8_is_scaled_to_unit_range(tmp_path):
    images = np.arange(3 * 4 * 4 * 3, dtype=np.uint8).reshape(3, 4, 4, 3)
    scene = load_scene(_course_npz(tmp_path / "u.npz", images))
    np.testing.assert_allclose(scene.images, images / 255.0, atol=1e-7, rtol=0)


@pytest.mark.parametrize("background, expected", [
    # straight alpha: rgb·a + bg·(1 − a) with rgb = (1, 0.5, 0), a = 0.25
    ("black", (0.25, 0.125, 0.0)),
    ("white", (1.0, 0.875, 0.75)),  # 0.25 + 0.75, 0.125 + 0.75, 0 + 0.75
])
def test_course_npz_rgba_is_composited_over_the_background(tmp_path, background, expected):
    images = np.zeros((2, 4, 4, 4), np.float32)
    images[...] = (1.0, 0.5, 0.0, 0.25)
    scene = load_scene(_course_npz(tmp_path / "rgba.npz", images), background=background)
    assert scene.images.shape == (2, 4, 4, 3)
    np.testing.assert_allclose(scene.images[0, 0, 0], expected, atol=1e-7, rtol=0)
    assert scene.background == ((0.0,) * 3 if background == "black" else (1.0,) * 3)


def test_course_npz_reads_near_and_far_when_present(tmp_path):
    images = np.zeros((2, 4, 4, 3), np.float32)
    scene = load_scene(_course_npz(tmp_path / "nf.npz", images, near=np.float32(0.5),
                                   far=np.float32(3.0)))
    assert (scene.near, scene.far) == (0.5, 3.0)


def test_npz_size_averages_blocks_and_scales_intrinsics(tmp_path):
    images = np.zeros((2, 4, 4, 3), np.float32)
    images[:, 0, 0] = 1.0  # one white pixel: its 2x2 block averages to 1/4
    scene = load_scene(_course_npz(tmp_path / "s.npz", images), size=2)
    assert scene.images.shape == (2, 2, 2, 3)
    np.testing.assert_allclose(scene.images[:, 0, 0], 0.25, atol=1e-7, rtol=0)
    np.testing.assert_allclose(scene.images[:, 1, 1], 0.0, atol=1e-7, rtol=0)
    # K scales with the image: fx 10 -> 5, the file's cx = W/2 = 2 -> 1, the image's centre,
    # which is pixel coordinate 0.5 with pixel centres at integers
    np.testing.assert_allclose(scene.intrinsics, [[5, 0, 0.5], [0, 5, 0.5], [0, 0, 1]],
                               atol=1e-6, rtol=0)


def test_resize_with_a_non_integral_factor_keeps_flat_images_flat():
    images = np.full((1, 6, 6, 3), 0.3, np.float32)
    images[..., 2] = 0.9
    K = np.array([[6.0, 0, 2.5], [0, 6.0, 2.5], [0, 0, 1]])  # principal point in the centre
    resized, K_new = resize_images(images, K, 4)
    assert resized.shape == (1, 4, 4, 3)
    np.testing.assert_allclose(resized[..., 0], 0.3, atol=1e-6, rtol=0)
    np.testing.assert_allclose(resized[..., 2], 0.9, atol=1e-6, rtol=0)
    # fx × 2/3; cx' = (cx + ½)·(2/3) − ½ = 1.5: still the centre of the 4-pixel image
    np.testing.assert_allclose(K_new, [[4, 0, 1.5], [0, 4, 1.5], [0, 0, 1]], atol=1e-12, rtol=0)


def test_scale_multiplies_translations_and_near_far(tmp_path):
    images = np.zeros((2, 4, 4, 3), np.float32)
    scene = load_scene(_course_npz(tmp_path / "sc.npz", images), scale=2.0)
    np.testing.assert_allclose(scene.poses[:, :3, 3], 2.0 * _cv_poses(2)[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(scene.poses[:, :3, :3], _cv_poses(2)[:, :3, :3], atol=0)
    np.testing.assert_allclose((scene.near, scene.far), (2 * COURSE_NEAR, 2 * COURSE_FAR),
                               rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# tiny_nerf npz


def test_tiny_nerf_npz_converts_opengl_poses_and_builds_intrinsics(tmp_path):
    cv = _cv_poses(3, radius=4.0)
    gl = (cv.astype(np.float64) @ GL_FLIP).astype(np.float32)
    images = np.random.default_rng(1).random((3, 6, 8, 3), dtype=np.float32)
    np.savez(tmp_path / "tiny.npz", images=images, poses=gl, focal=np.float64(7.5))
    scene = load_scene(tmp_path / "tiny.npz")
    np.testing.assert_allclose(scene.poses, cv, atol=1e-6, rtol=0)
    # fx = fy = focal, cx = W/2 − ½ = 3.5, cy = H/2 − ½ = 2.5 (pixel centres at integers)
    np.testing.assert_allclose(scene.intrinsics, [[7.5, 0, 3.5], [0, 7.5, 2.5], [0, 0, 1]],
                               atol=1e-6, rtol=0)
    assert (scene.near, scene.far) == (2.0, 6.0)
    np.testing.assert_array_equal(scene.images, images)


# ---------------------------------------------------------------------------------------------
# Blender folders


def test_blender_folder_composites_then_downscales_in_json_order(tmp_path):
    rng = np.random.default_rng(2)
    rgba = rng.integers(0, 256, (3, 8, 8, 4), dtype=np.uint8)
    names = ["r_2", "r_0", "r_10"]  # JSON order, not the sorted file names, is the frame order
    folder = _blender_folder(tmp_path / "blender", rgba, names, angle=0.69)
    scene = load_scene(folder, size=4)

    straight = rgba.astype(np.float64) / 255.0
    over_black = straight[..., :3] * straight[..., 3:]
    expected = over_black.reshape(3, 4, 2, 4, 2, 3).mean(axis=(2, 4))
    np.testing.assert_allclose(scene.images, expected, atol=1e-6, rtol=0)
    expected_poses = _cv_poses(3, 4.0).astype(np.float64)
    expected_poses[:, :3, 3] /= 3.0  # default scale 1/3
    np.testing.assert_allclose(scene.poses, expected_poses, atol=1e-6, rtol=0)
    focal = 0.5 * 4 / math.tan(0.5 * 0.69)  # at the loaded width
    # cx = cy = W/2 − ½ at the loaded width: the centre of the 4-pixel image
    np.testing.assert_allclose(scene.intrinsics, [[focal, 0, 1.5], [0, focal, 1.5], [0, 0, 1]],
                               rtol=1e-6, atol=0)
    assert (scene.near, scene.far) == (COURSE_NEAR, COURSE_FAR)

    white = load_scene(folder / "transforms_train.json", background="white")  # the json works too
    expected_white = over_black + (1.0 - straight[..., 3:])
    np.testing.assert_allclose(white.images, expected_white, atol=1e-6, rtol=0)
    assert white.background == (1.0, 1.0, 1.0) and white.images.shape == (3, 8, 8, 3)


def test_lego_blender_folder_reproduces_lego_100_npz(shared_data):
    folder, npz = shared_data / "lego_blender_200", shared_data / "lego_100.npz"
    if not (folder / "transforms_train.json").is_file() or not npz.is_file():
        pytest.skip("lego_blender_200/ or lego_100.npz missing from the shared data folder")
    from_blender = load_scene(folder, size=100)
    from_npz = load_scene(npz)
    reference = np.load(npz)
    np.testing.assert_allclose(from_blender.poses, reference["poses"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(from_blender.images, reference["images"], atol=1 / 255, rtol=0)
    # 0.5 · 100 / tan(0.5 · camera_angle_x) = 138.889 = the file's fx; cx = cy = W/2 − ½ = 49.5
    # from both (the file's 50 is the image's centre, pixel centres at u + ½)
    np.testing.assert_allclose(from_blender.intrinsics, from_npz.intrinsics, atol=1e-3, rtol=0)
    np.testing.assert_allclose(from_npz.intrinsics[:2, 2], reference["intrinsics"][:2, 2] - 0.5,
                               atol=1e-6, rtol=0)
    np.testing.assert_allclose(from_npz.intrinsics[[0, 1], [0, 1]], 138.889, atol=1e-3, rtol=0)
    assert (from_blender.near, from_blender.far) == (from_npz.near, from_npz.far) == (0.667, 2.0)
    # lego cameras sit at radius 1.344 around the origin: the bounds see that
    center, radius = from_npz.scene_bounds()
    np.testing.assert_allclose(center, 0.0, atol=1e-3)
    assert radius == pytest.approx(min(1.344 - 0.667, 2 - 1.344), abs=2e-3)


# ---------------------------------------------------------------------------------------------
# bad inputs: one-line UserError naming the file


def _truncated(tmp_path):
    path = _course_npz(tmp_path / "trunc.npz", np.zeros((2, 4, 4, 3), np.float32))
    path.write_bytes(path.read_bytes()[:300])
    return path


def _wrong_keys(tmp_path):
    path = tmp_path / "keys.npz"
    np.savez(path, pictures=np.zeros((2, 4, 4, 3)), poses=_cv_poses(2))
    return path


def _bad_pose(tmp_path, name, change):
    poses = _cv_poses(2).astype(np.float64)
    change(poses[1])
    return _course_npz(tmp_path / name, np.zeros((2, 4, 4, 3), np.float32), poses=poses)


def _nan_pose(tmp_path):
    return _bad_pose(tmp_path, "nanpose.npz", lambda p: p.__setitem__((0, 3), np.nan))


def _scaled_rotation(tmp_path):
    return _bad_pose(tmp_path, "scaled.npz", lambda p: p[:3, :3].__imul__(1.01))


def _reflection(tmp_path):
    return _bad_pose(tmp_path, "mirror.npz", lambda p: p[:3, 0].__imul__(-1.0))


def _out_of_range(tmp_path):
    return _course_npz(tmp_path / "bright.npz", np.full((2, 4, 4, 3), 1.5, np.float32))


def _count_mismatch(tmp_path):
    return _course_npz(tmp_path / "count.npz", np.zeros((3, 4, 4, 3), np.float32),
                       poses=_cv_poses(2))


def _empty_folder(tmp_path):
    (tmp_path / "emptyscene").mkdir()
    return tmp_path / "emptyscene"


def _missing_png(tmp_path):
    folder = _blender_folder(tmp_path / "blendermissing", np.zeros((2, 4, 4, 4), np.uint8),
                             ["r_0", "r_1"])
    (folder / "train" / "r_1.png").unlink()
    return folder


def _bad_json(tmp_path):
    (tmp_path / "badjson").mkdir()
    (tmp_path / "badjson" / "transforms_train.json").write_text("{ not json")
    return tmp_path / "badjson"


def _text_as_npz(tmp_path):
    path = tmp_path / "text.npz"
    path.write_text("not a zip archive")
    return path


def _not_a_scene(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("hello")
    return path


@pytest.mark.parametrize("make_bad, file_name, problem", [
    (_truncated, "trunc.npz", "truncated or corrupt"),
    (_text_as_npz, "text.npz", "not an npz archive"),
    (_wrong_keys, "keys.npz", "wrong keys"),
    (_nan_pose, "nanpose.npz", "NaN"),
    (_scaled_rotation, "scaled.npz", "not a rigid"),
    (_reflection, "mirror.npz", "not a rigid"),
    (_out_of_range, "bright.npz", "[0, 1]"),
    (_count_mismatch, "count.npz", "2 poses for 3 images"),
    (_empty_folder, "emptyscene", "no transforms_train.json or transforms.json in empty folder"),
    (_missing_png, "r_1.png", "missing image"),
    (_bad_json, "transforms_train.json", "not JSON"),
    (_not_a_scene, "notes.txt", "not a scene"),
    (lambda tmp_path: tmp_path / "absent.npz", "absent.npz", "no such file"),
])
def test_bad_input_raises_one_line_user_error_naming_the_file(tmp_path, make_bad, file_name,
                                                              problem):
    with pytest.raises(UserError) as caught:
        load_scene(make_bad(tmp_path))
    message = str(caught.value)
    assert file_name in message and problem in message, message
    assert "\n" not in message


@pytest.mark.parametrize("option, kwargs", [
    ("--size", {"size": 0}),
    ("--background", {"background": "pink"}),
    ("--scale", {"scale": -1.0}),
])
def test_bad_options_name_the_option(option, kwargs):
    with pytest.raises(UserError, match=option):
        load_scene("procedural", **kwargs)


# ---------------------------------------------------------------------------------------------
# the built-in scene through load_scene, saving, bounds, splits


def test_procedural_by_name_and_background(tmp_path):
    black = load_scene("procedural", size=16)
    white = load_scene("procedural", size=16, background="white")
    assert black.images.shape == (100, 16, 16, 3) and black.name == "procedural"
    np.testing.assert_allclose(black.images[:, 0, 0], 0.0, atol=0)  # corners show background
    np.testing.assert_allclose(white.images[:, 0, 0], 1.0, atol=0)
    assert white.background == (1.0, 1.0, 1.0)


def test_save_course_npz_round_trips(tmp_path):
    scene = load_scene("procedural", size=12, scale=0.5)
    path = tmp_path / "scene.npz"
    save_course_npz(scene, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.npz"]  # no temporary left
    with np.load(path) as raw:
        assert sorted(raw.files) == ["far", "images", "intrinsics", "near", "poses"]
        assert raw["images"].dtype == np.float32
    back = load_scene(path)
    np.testing.assert_array_equal(back.images, scene.images)
    np.testing.assert_array_equal(back.poses, scene.poses)
    np.testing.assert_array_equal(back.intrinsics, scene.intrinsics)
    np.testing.assert_allclose((back.near, back.far), (scene.near, scene.far), rtol=1e-6)
    with np.load(path) as raw:  # the file holds Blender's convention: cx = W/2, the centre
        np.testing.assert_allclose(raw["intrinsics"][:2, 2], 6.0, atol=1e-6, rtol=0)


def test_loaded_camera_looks_through_the_image_centre(tmp_path):
    """A file's cx = W/2 is the centre of the image (Blender: pixel u covers [u, u + 1)), so
    with an even W the optical axis passes midway between the two middle pixels' rays, and
    corner rays are mirror images; at the file's cx itself they would be half a pixel off."""
    scene = load_scene(_course_npz(tmp_path / "c.npz", np.zeros((1, 4, 4, 3), np.float32)))
    K = torch.as_tensor(scene.intrinsics)
    _, directions = get_rays(4, 4, K, torch.eye(4))
    torch.testing.assert_close(directions[1:3, 1:3].mean(dim=(0, 1)),
                               torch.tensor([0.0, 0.0, 1.0]), atol=1e-7, rtol=0)
    torch.testing.assert_close(directions[0, 0, :2], -directions[3, 3, :2], atol=1e-7, rtol=0)


def test_split_views_default_is_spread_and_partitions():
    train, test = split_views(100)
    np.testing.assert_array_equal(test, [0, 25, 50, 74, 99])  # linspace(0, 99, 5) rounded
    np.testing.assert_array_equal(np.sort(np.concatenate((train, test))), np.arange(100))
    assert split_views(3)[1].tolist() == [0, 2]  # fewer views: at most n − 1 held out
    train, test = split_views(10, holdout=[7, 2])
    assert test.tolist() == [2, 7] and len(train) == 8 and 2 not in train


@pytest.mark.parametrize("holdout, problem", [
    ([100], "out of range"), ([-1], "out of range"), ([3, 3], "twice"),
    (list(range(5)), "no training views"), ([1.5], "integers"),
])
def test_split_views_rejects_bad_holdout_naming_the_option(holdout, problem):
    n_views = 5 if problem == "no training views" else 100
    with pytest.raises(UserError, match="--holdout") as caught:
        split_views(n_views, holdout)
    assert problem in str(caught.value)


def test_data_modules_do_not_import_torch():
    code = ("import sys, train.data, train.procedural, train.scene; "
            "train.data.load_scene('procedural', size=4); "
            "sys.exit('torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr or "train.data pulled in torch"


# ---------------------------------------------------------------------------------------------
# transforms sources: nerf_synthetic splits, nerfstudio and instant-ngp (tests/train/conftest.py)


def test_the_three_layouts_load_the_same_scene(scene_folders):
    from train.procedural import FAR, NEAR

    synthetic = load_scene(scene_folders.nerf_synthetic, background="white")  # train split
    # transforms.json keeps the file's units: --scale 1/3 gives the nerf_synthetic frame
    ngp = load_scene(scene_folders.instant_ngp, background="white", scale=1 / 3)
    nerfstudio = load_scene(scene_folders.nerfstudio, scale=1 / 3)
    assert ngp.n_views == 6  # no split lists: every frame
    truth = scene_folders.rgba[:4].astype(np.float64) / 255.0
    over_white = truth[..., :3] * truth[..., 3:] + 1.0 - truth[..., 3:]
    for scene in (synthetic, ngp, nerfstudio):
        np.testing.assert_allclose(scene.poses[:4, :3, 3] * 3.0, scene_folders.poses[:4, :3, 3],
                                   atol=1e-5, rtol=0)
        np.testing.assert_allclose(scene.poses[:4, :3, :3], scene_folders.poses[:4, :3, :3],
                                   atol=1e-6, rtol=0)
        np.testing.assert_allclose(scene.camera(0), synthetic.intrinsics, atol=1e-5, rtol=0)
    np.testing.assert_allclose(synthetic.images, over_white, atol=1e-6, rtol=0)
    np.testing.assert_allclose(ngp.images[:4], over_white, atol=1e-6, rtol=0)
    np.testing.assert_allclose(synthetic.alpha, truth[..., 3], atol=1e-6, rtol=0)
    assert nerfstudio.alpha is None and nerfstudio.n_views == 4  # JPEGs: opaque
    assert synthetic.names == [f"train/r_{i}" for i in range(4)]
    assert (synthetic.near, synthetic.far) == (pytest.approx(NEAR), pytest.approx(FAR))
    assert synthetic.bounds is None and ngp.bounds is not None
    # instant-ngp's box: centre 0, half side 1/(2·0.33) in the file's units, × 1/3 here
    center, radius = ngp.scene_bounds()
    np.testing.assert_allclose(center, 0.0, atol=1e-6)
    assert radius == pytest.approx(1 / 0.66 / 3, rel=1e-6)
    # nerfstudio: bounds from its cameras (transforms.derive_bounds), near < the cameras < far
    distance = np.linalg.norm(nerfstudio.poses[:, :3, 3], axis=1)
    assert 0 < nerfstudio.near < distance.min() and distance.max() < nerfstudio.far
    test = load_scene(scene_folders.nerf_synthetic, split="test")
    assert test.names == ["test/r_4", "test/r_5"]
    assert load_scene(scene_folders.nerf_synthetic, split="train+test").n_views == 6


def test_per_frame_sizes_need_a_common_width(tmp_path):
    frames = [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist(), "w": 16, "h": 8,
               "fl_x": 20.0},
              {"file_path": "b.png", "transform_matrix": np.eye(4).tolist(), "w": 32, "h": 16,
               "fl_x": 40.0, "cx": 15.0}]
    for name, (W, H) in (("a.png", (16, 8)), ("b.png", (32, 16))):
        Image.new("RGBA", (W, H), (10, 20, 30, 255)).save(tmp_path / name)
    (tmp_path / "transforms.json").write_text(json.dumps({"frames": frames}))
    with pytest.raises(UserError, match=r"frame 1 \(b\): 32x16 pixels, but .*frame 0 \(a\) has "
                                        r"16x8: pass --size"):
        load_scene(tmp_path)
    scene = load_scene(tmp_path, size=16)
    assert scene.images.shape == (2, 8, 16, 3) and scene.view_intrinsics is not None
    # b at half size: fx 40/2, the file's cx 15 (image plane) -> 7.5 -> 7.5 − ½ = 7;
    # a as it was: cx 16/2 − ½
    np.testing.assert_allclose(scene.camera(0), [[20, 0, 7.5], [0, 20, 3.5], [0, 0, 1]])
    np.testing.assert_allclose(scene.camera(1), [[20, 0, 7.0], [0, 20, 3.5], [0, 0, 1]])
    np.testing.assert_allclose(scene.camera(np.array([1, 0])),
                               scene.view_intrinsics[[1, 0]])


def test_splits_belong_to_transforms_sources(tmp_path):
    with pytest.raises(UserError, match="--split test: procedural has one set of views"):
        load_scene("procedural", size=4, split="test")
    assert load_scene("procedural", size=4, split="all").n_views == 100


def test_a_path_that_is_no_scene_names_every_kind_of_data(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes.txt").write_text("")
    for path in (tmp_path / "missing", tmp_path / "empty", tmp_path / "notes.txt"):
        with pytest.raises(UserError) as refused:
            load_scene(path)
        message = str(refused.value)
        assert str(path) in message and "LLFF" in message and "COLMAP" in message, message

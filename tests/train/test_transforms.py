"""train/transforms.py: nerf_synthetic, nerfstudio and instant-ngp layouts, intrinsics, splits,
bounds, the image reader, and one-line errors for every bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from export.format.errors import UserError
from train.rays import get_rays
from train.images import read_image
from train.transforms import ALL, available_splits, default_split, derive_bounds, read_split


def _cameras(split):
    """(poses [N, 4, 4], K [N, 3, 3], sizes) of a split, K from each image's size."""
    Ks, sizes = [], []
    for frame in split.frames:
        H, W = read_image(frame.image_path).shape[:2]
        Ks.append(frame.intrinsics(W, H))
        sizes.append((H, W))
    return np.stack([f.pose for f in split.frames]), np.stack(Ks), sizes


def _rays(poses, Ks, sizes):
    out = []
    for pose, K, (H, W) in zip(poses, Ks, sizes):
        o, d = get_rays(H, W, torch.as_tensor(K), torch.as_tensor(pose))
        out.append(torch.cat([o, d], -1).numpy())
    return np.stack(out)


# ---------------------------------------------------------------------------------------------
# the three layouts agree


def test_three_layouts_give_the_same_cameras_and_rays(scene_folders):
    synthetic = read_split(scene_folders.nerf_synthetic)  # default: train
    nerfstudio = read_split(scene_folders.nerfstudio)  # train_filenames
    ngp = read_split(scene_folders.instant_ngp)  # no split lists: all frames
    assert (synthetic.kind, synthetic.split, len(synthetic.frames)) == ("nerf_synthetic",
                                                                        "train", 4)
    assert (nerfstudio.split, len(nerfstudio.frames)) == ("train", 4)
    assert (ngp.kind, ngp.split, len(ngp.frames)) == ("transforms", ALL, 6)
    assert [f.name for f in synthetic.frames] == [f"train/r_{i}" for i in range(4)]
    assert nerfstudio.frames[0].name == "images/frame_00001"

    cameras = [_cameras(s) for s in (synthetic, nerfstudio, ngp)]
    for poses, Ks, sizes in cameras:
        np.testing.assert_allclose(poses[:4], scene_folders.poses[:4], atol=1e-6, rtol=0)
        assert sizes[:4] == [(16, 16)] * 4
    rays = [_rays(p[:4], K[:4], s[:4]) for p, K, s in cameras]
    np.testing.assert_allclose(rays[1], rays[0], atol=1e-6, rtol=0)
    np.testing.assert_allclose(rays[2], rays[0], atol=1e-6, rtol=0)


def test_three_layouts_read_the_same_images(scene_folders):
    synthetic = read_split(scene_folders.nerf_synthetic, "train+test")
    ngp = read_split(scene_folders.instant_ngp, ALL)
    nerfstudio = read_split(scene_folders.nerfstudio, "train")
    expected = scene_folders.rgba.astype(np.float32) / 255.0
    for a, b, truth in zip(synthetic.frames, ngp.frames, expected):
        np.testing.assert_array_equal(read_image(a.image_path), truth)
        np.testing.assert_array_equal(read_image(b.image_path), truth)
    for frame, truth in zip(nerfstudio.frames, expected):
        jpeg = read_image(frame.image_path)  # RGB over black, lossy
        assert jpeg.shape == (16, 16, 3)
        over_black = truth[..., :3] * truth[..., 3:]
        assert np.abs(jpeg - over_black).max() < 4 / 255  # quality 100, 4:4:4


def test_camera_angle_x_and_fl_x_give_the_same_intrinsics(scene_folders):
    (angle_frame,) = read_split(scene_folders.nerf_synthetic, "train").frames[:1]
    (focal_frame,) = read_split(scene_folders.nerfstudio, "train").frames[:1]
    focal = 0.5 * 16 / math.tan(0.5 * scene_folders.camera_angle_x)
    # cx = W/2 in the file is the image's centre; pixel centres at integers: 8 − ½ = 7.5
    expected = [[focal, 0, 7.5], [0, focal, 7.5], [0, 0, 1]]
    np.testing.assert_allclose(angle_frame.intrinsics(16, 16), expected, rtol=1e-12, atol=0)
    np.testing.assert_allclose(focal_frame.intrinsics(16, 16), expected, rtol=1e-12, atol=1e-12)
    # at another width camera_angle_x follows the image (the 800 px train, 200 px test case)
    np.testing.assert_allclose(angle_frame.intrinsics(64, 32)[[0, 0, 1], [0, 2, 2]],
                               [4 * focal, 31.5, 15.5], rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# intrinsics, file paths, splits


def _write(folder: Path, meta: dict, images: dict[str, tuple[int, int]]) -> Path:
    """transforms.json with `meta`, plus grey images {relative path: (W, H)}."""
    for name, (W, H) in images.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (W, H), (128, 128, 128)).save(folder / name)
    (folder / "transforms.json").write_text(json.dumps(meta))
    return folder / "transforms.json"


def _eye(t=(0.0, 0.0, 4.0)):
    pose = np.eye(4)
    pose[:3, 3] = t
    return pose.tolist()


def test_per_frame_intrinsics_and_sizes(tmp_path):
    path = _write(tmp_path, {
        "fl_x": 20.0, "w": 16, "h": 16,  # top level: frames without their own
        "frames": [
            {"file_path": "a.png", "transform_matrix": _eye()},
            {"file_path": "b.png", "transform_matrix": _eye(), "fl_x": 30.0, "fl_y": 31.0,
             "cx": 11.0, "cy": 6.5, "w": 24, "h": 12},
            {"file_path": "c.png", "transform_matrix": _eye(), "w": 8, "h": 8,
             "camera_angle_y": 2 * math.atan(0.5)},
        ]}, {"a.png": (16, 16), "b.png": (24, 12), "c.png": (8, 8)})
    a, b, c = read_split(path).frames
    np.testing.assert_allclose(a.intrinsics(16, 16), [[20, 0, 7.5], [0, 20, 7.5], [0, 0, 1]])
    np.testing.assert_allclose(b.intrinsics(24, 12), [[30, 0, 10.5], [0, 31, 6], [0, 0, 1]])
    # the frame's fl_x wins over camera_angle_y: fx = 20 (top), fy = 0.5·8/tan(atan ½) = 8
    np.testing.assert_allclose(c.intrinsics(8, 8), [[20, 0, 3.5], [0, 8, 3.5], [0, 0, 1]])


def test_one_focal_axis_gives_square_pixels(tmp_path):
    path = _write(tmp_path, {"camera_angle_y": 2 * math.atan(0.25), "frames": [
        {"file_path": "a.png", "transform_matrix": _eye()}]}, {"a.png": (12, 8)})
    # fy = 0.5·8 / 0.25 = 16 = fx; cx = 6 − ½, cy = 4 − ½
    np.testing.assert_allclose(read_split(path).frames[0].intrinsics(12, 8),
                               [[16, 0, 5.5], [0, 16, 3.5], [0, 0, 1]], rtol=1e-12)


def test_file_paths_with_and_without_extensions(tmp_path):
    images = {"images/a.png": (4, 4), "images/b.jpg": (4, 4), "images/c.JPEG": (4, 4),
              "images/frame.jpg": (4, 4), "images/d.jpeg": (4, 4)}
    path = _write(tmp_path, {"fl_x": 4.0, "frames": [
        {"file_path": p, "transform_matrix": _eye()}
        for p in ("./images/a", "images/b.jpg", "images/c.JPEG", "images/frame.jpg",
                  "images\\d")]}, images)
    frames = read_split(path).frames
    assert [f.image_path.name for f in frames] == ["a.png", "b.jpg", "c.JPEG", "frame.jpg",
                                                   "d.jpeg"]
    assert [f.name for f in frames] == ["images/a", "images/b", "images/c", "images/frame",
                                        "images/d"]


def test_splits_join_default_and_list(scene_folders):
    assert available_splits(scene_folders.nerf_synthetic) == ["test", "train"]
    assert available_splits(scene_folders.nerfstudio) == [ALL, "train", "test"]
    assert available_splits(scene_folders.instant_ngp) == [ALL]
    assert default_split(scene_folders.nerfstudio, "test") == "test"
    assert default_split(scene_folders.instant_ngp, "test") == ALL
    joined = read_split(scene_folders.nerf_synthetic, "train+test")
    assert [f.name for f in joined.frames] == [f"train/r_{i}" for i in range(4)] + [
        "test/r_4", "test/r_5"]
    test = read_split(scene_folders.nerfstudio, "test")
    assert [f.name for f in test.frames] == ["images/frame_00005", "images/frame_00006"]
    # a transforms_<split>.json given by name is that split
    only = read_split(scene_folders.nerf_synthetic / "transforms_test.json")
    assert only.split == "test" and len(only.frames) == 2
    assert default_split(scene_folders.nerf_synthetic / "transforms_train.json", "test") == \
        "train"  # the one split there is


# ---------------------------------------------------------------------------------------------
# bounds


def test_instant_ngp_box_in_the_files_frame(scene_folders, tmp_path):
    # scale 0.33, offset 0.5, aabb_scale 1: ngp's unit cube is centred at p = 0, half 1/0.66
    box = read_split(scene_folders.instant_ngp).box
    np.testing.assert_allclose(box[0], 0.0, atol=1e-12)
    assert box[1] == pytest.approx(1 / 0.66, rel=1e-12)
    meta = json.loads((scene_folders.instant_ngp / "transforms.json").read_text())
    meta.update(scale=0.5, offset=[0.5, 0.0, 1.0], aabb_scale=4)
    (scene_folders.instant_ngp / "transforms.json").write_text(json.dumps(meta))
    center, half = read_split(scene_folders.instant_ngp).box
    # (0.5 − offset) / scale = (0, 1, −1); half side 4 / (2 · 0.5) = 4
    np.testing.assert_allclose(center, [0.0, 1.0, -1.0], atol=1e-12)
    assert half == pytest.approx(4.0)
    meta["aabb"] = [[-1.0, -2.0, 0.0], [1.0, 2.0, 1.0]]  # instant-ngp: wins over scale/offset
    (scene_folders.instant_ngp / "transforms.json").write_text(json.dumps(meta))
    center, half = read_split(scene_folders.instant_ngp).box
    np.testing.assert_allclose(center, [0.0, 0.0, 0.5], atol=1e-12)
    assert half == pytest.approx(4 * 4 / 2)  # aabb_scale 4 × longest side 4 / 2
    assert read_split(scene_folders.nerfstudio).box is None


def test_derive_bounds_from_cameras_on_a_sphere():
    from train.procedural import orbit_pose

    d, angle, W = 4.0, 0.7, 20
    poses = np.stack([orbit_pose(a, e, d) for a, e in ((0, 10), (90, 30), (200, 50), (300, 70))])
    focal = 0.5 * W / math.tan(0.5 * angle)
    K = np.array([[focal, 0, W / 2 - 0.5], [0, focal, W / 2 - 0.5], [0, 0, 1]])
    bounds = derive_bounds(poses, [K] * 4, [(W, W)] * 4)
    # the farthest corner is W/2 from the principal point on both axes: tan θ = √2·tan(0.35)
    radius = d * math.sin(math.atan(math.sqrt(2) * math.tan(0.5 * angle)))
    np.testing.assert_allclose(bounds.center, 0.0, atol=1e-9)
    assert bounds.radius == pytest.approx(radius, rel=1e-9)
    assert (bounds.near, bounds.far) == (pytest.approx(d - radius), pytest.approx(d + radius))
    boxed = derive_bounds(poses, [K] * 4, [(W, W)] * 4, box=(np.array([0.0, 0.0, 1.0]), 0.5))
    distances = np.linalg.norm(poses[:, :3, 3] - [0, 0, 1], axis=1)
    assert boxed.near == pytest.approx(distances.min() - 0.5 * math.sqrt(3))
    assert boxed.far == pytest.approx(distances.max() + 0.5 * math.sqrt(3))
    assert boxed.radius == 0.5


def test_derive_bounds_for_parallel_axes_looks_ahead_by_the_spread():
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 0, 3] = [0.0, 1.0, 2.0]  # side by side, all looking down +z
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]])
    bounds = derive_bounds(poses, [K] * 3, [(10, 10)] * 3)
    # mean (1, 0, 0) moved forward by the spread 1
    np.testing.assert_allclose(bounds.center, [1.0, 0.0, 1.0], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# bad input: one line naming the file and the frame or key


def _break(scene_folders, change, layout="nerfstudio"):
    folder = getattr(scene_folders, layout)
    path = next(folder.glob("transforms*.json")) if layout != "nerf_synthetic" else \
        folder / "transforms_train.json"
    meta = json.loads(path.read_text())
    change(meta, folder)
    path.write_text(json.dumps(meta))
    return folder


def _set(key, value, frame=None):
    def change(meta, folder):
        (meta["frames"][frame] if frame is not None else meta)[key] = value
    return change


def _drop(key, frame):
    def change(meta, folder):
        del meta["frames"][frame][key]
    return change


def _nan_pose(meta, folder):
    meta["frames"][2]["transform_matrix"][0][3] = float("nan")


def _unreadable(meta, folder):
    (folder / "images" / "frame_00002.jpg").write_text("not a picture")


def _missing(meta, folder):
    (folder / "images" / "frame_00003.jpg").unlink()


def _scaled_pose(meta, folder):
    meta["frames"][1]["transform_matrix"][0][0] = 2.0


BAD = [
    (_drop("transform_matrix", 1), "frame 1 needs 'transform_matrix'", None),
    (_drop("file_path", 0), "frame 0 needs 'file_path'", None),
    (_set("camera_model", "OPENCV_FISHEYE"), "camera_model 'OPENCV_FISHEYE'", None),
    (_set("k1", 0.1), "distortion k1", None),
    (_set("p2", -0.001, frame=3), "frame 3 distortion p2", None),
    (_set("fl_x", "wide", frame=2), "frame 2 'fl_x' must be a finite number", None),
    (_set("fl_y", float("nan"), frame=0), "frame 0 'fl_y' must be a finite number", None),
    (_set("w", 0, frame=0), "frame 0 'w' must be a positive integer", None),
    (_nan_pose, "frame 2: pose 0 contains NaN", None),
    (_scaled_pose, "frame 1: pose 0 is not a rigid", None),
    (_set("transform_matrix", [[1, 0, 0]], frame=1), "frame 1 transform_matrix must be 4x4",
     None),
    (_missing, "frame 2 (images/frame_00003.jpg): missing image", None),
    (_set("frames", []), "'frames' is empty", None),
    (_set("train_filenames", []), "split 'train' has no frames", None),
    (_set("train_filenames", ["images/nope.jpg"]), "lists 'images/nope.jpg', which no frame",
     None),
    (_set("is_fisheye", True), "is_fisheye", None),
    (_set("offset", [1, 2]), "'offset' must be a number or 3 numbers", "instant_ngp"),
    (_set("camera_angle_x", 4.0), "'camera_angle_x' must be in (0, π)", "nerf_synthetic"),
]


@pytest.mark.parametrize("change, problem, layout", BAD)
def test_bad_input_is_one_line_naming_file_and_frame(scene_folders, change, problem, layout):
    folder = _break(scene_folders, change, layout or "nerfstudio")
    with pytest.raises(UserError) as caught:
        read_split(folder)
    message = str(caught.value)
    assert "transforms" in message and problem in message, message
    assert "\n" not in message


def test_image_level_errors_name_the_frame(scene_folders):
    _break(scene_folders, _unreadable)
    frame = read_split(scene_folders.nerfstudio, ALL).frames[1]
    with pytest.raises(UserError, match=r"transforms.json: frame 1 .*not an image Pillow can read"):
        read_image(frame.image_path, frame.where)
    with pytest.raises(UserError, match=r"frame 1 .*the image is 8x16 but its intrinsics are "
                                        r"for w, h = 16x16"):
        frame.intrinsics(8, 16)
    nofocal = _write(scene_folders.nerfstudio, {"frames": [
        {"file_path": "images/frame_00001.jpg", "transform_matrix": _eye()}]}, {})
    with pytest.raises(UserError, match=r"frame 0 .*no focal length"):
        read_split(nofocal).frames[0].intrinsics(16, 16)


@pytest.mark.parametrize("layout, split, problem", [
    ("nerf_synthetic", "val", "no transforms_val.json (splits here: test, train)"),
    ("nerfstudio", "val", "no 'val' split"),
    ("instant_ngp", "test", "splits here: all"),
    ("nerf_synthetic", "train+", "--split must name splits joined by '+'"),
])
def test_unknown_splits_are_named(scene_folders, layout, split, problem):
    with pytest.raises(UserError) as caught:
        read_split(getattr(scene_folders, layout), split)
    assert problem in str(caught.value), str(caught.value)


def test_not_a_transforms_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="empty: no transforms_train.json or transforms.json "
                                        "in empty folder"):
        read_split(tmp_path / "empty")
    (tmp_path / "transforms.json").write_text("{not json")
    with pytest.raises(UserError, match="transforms.json: not JSON"):
        read_split(tmp_path)

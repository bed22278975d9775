"""train/colmap.py: COLMAP models written by hand here in both formats (cameras, images,
points3D as .bin and .txt), 10 cameras looking at a cloud of points; the poses, K's half-pixel
shift, the split, the depth bounds, forward vs 360° detection and the refusals."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from export.format.conventions import pose_to_data_frame
from export.format.errors import UserError
from export.format.scene_model import FORWARD
from train.colmap import (camera_to_world, depth_bounds, is_colmap_folder, is_forward_facing,
                          load_colmap, read_model)

W, H = 16, 12
FX, FY, CX, CY = 14.0, 13.0, 8.3, 5.9
"""The fixtures' PINHOLE camera, principal point in COLMAP's image-plane coordinates."""
MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4,
             "OPENCV_FISHEYE": 5}
"""COLMAP's ids (src/colmap/sensor/models.h), written out again here on purpose."""


# --- fixtures ----------------------------------------------------------------------------------

def look_at(centre, target, down_hint) -> np.ndarray:
    """[4, 4] OpenCV camera-to-world at `centre` looking at `target`."""
    forward = np.asarray(target, float) - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(down_hint, forward)
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack((right, np.cross(forward, right), forward), axis=1)
    pose[:3, 3] = centre
    return pose


def qvec_of(R) -> np.ndarray:
    """Hamilton (w, x, y, z) of a rotation matrix, w >= 0 (the copysign method)."""
    w, x, y, z = (0.5 * math.sqrt(max(0.0, 1 + s0 * R[0, 0] + s1 * R[1, 1] + s2 * R[2, 2]))
                  for s0, s1, s2 in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)))
    return np.array([w, math.copysign(x, R[2, 1] - R[1, 2]), math.copysign(y, R[0, 2] - R[2, 0]),
                     math.copysign(z, R[1, 0] - R[0, 1])])


@dataclass
class Capture:
    poses: np.ndarray
    """[N, 4, 4] ground-truth OpenCV camera-to-world."""
    points: np.ndarray
    """[P, 3] world points."""
    cameras: list = field(default_factory=lambda: [(1, "PINHOLE", W, H, [FX, FY, CX, CY])])
    """(id, model, width, height, params) rows."""
    camera_of_view: list | None = None
    point_ids: np.ndarray = None
    image_ids: list = None
    names: list = None
    observed: list = None
    """Per view, the indices of the points it observes (its POINTS2D with an id)."""
    keypoints: list = None
    """Per view, [n, 2] their (x, y) in COLMAP's image-plane coordinates."""

    def __post_init__(self):
        n = len(self.poses)
        self.camera_of_view = self.camera_of_view or [1] * n
        self.point_ids = 1000 + 7 * np.arange(len(self.points))  # not contiguous, as COLMAP's
        self.image_ids = [100 + 3 * i for i in range(n)]
        self.names = [f"frame_{i:03d}.png" for i in range(n)]
        rng = np.random.default_rng(1)
        self.observed, self.keypoints = [], []
        for pose in self.poses:
            R, t = pose[:3, :3].T, -pose[:3, :3].T @ pose[:3, 3]  # world -> camera
            cam = self.points @ R.T + t
            u = FX * cam[:, 0] / cam[:, 2] + CX
            v = FY * cam[:, 1] / cam[:, 2] + CY
            inside = (cam[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            seen = np.flatnonzero(inside & (rng.random(len(self.points)) < 0.7))
            self.observed.append(seen)
            self.keypoints.append(np.stack((u[seen], v[seen]), axis=1))

    def depths(self, view: int) -> np.ndarray:
        """z-depths in camera `view` of the points it observes."""
        pose = self.poses[view]
        R, t = pose[:3, :3].T, -pose[:3, :3].T @ pose[:3, 3]
        return (self.points[self.observed[view]] @ R.T + t)[:, 2]


def forward_capture(n: int = 10) -> Capture:
    """Cameras on a 1-unit patch of the plane z = 0 all looking at (0, 0, 10) (under 10° off
    their mean), points in front at z 4..12."""
    rng = np.random.default_rng(0)
    poses = [look_at(np.array([rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), 0.0]),
                     [0.0, 0.0, 10.0], [0.0, 1.0, 0.0]) for _ in range(n)]
    points = np.stack([rng.uniform(-3, 3, 300), rng.uniform(-2, 2, 300),
                       rng.uniform(4, 12, 300)], axis=1)
    return Capture(np.array(poses), points)


def object_capture(n: int = 10) -> Capture:
    """Cameras on a circle of radius 4 (1 above the points' centre) looking at the origin,
    points in the cube [−1, 1]³."""
    rng = np.random.default_rng(0)
    poses = [look_at(np.array([4 * math.cos(a), 4 * math.sin(a), 1.0]), [0.0, 0.0, 0.0],
                     [0.0, 0.0, -1.0]) for a in 2 * math.pi * np.arange(n) / n]
    return Capture(np.array(poses), rng.uniform(-1, 1, (200, 3)))


def write_model(folder: Path, capture: Capture, fmt: str, views=None) -> None:
    """sparse model files of `capture` in `fmt` ("bin" or "txt"); views: which to register
    (default all), written in reverse order of id (the loader sorts by name)."""
    folder.mkdir(parents=True, exist_ok=True)
    views = range(len(capture.poses)) if views is None else views
    records = []
    for i in reversed(list(views)):
        R = capture.poses[i][:3, :3].T
        t = -R @ capture.poses[i][:3, 3]
        ids = np.full(len(capture.observed[i]) + 2, -1, np.int64)  # two keypoints without a point
        ids[2:] = capture.point_ids[capture.observed[i]]
        xys = np.concatenate([[[1.5, 2.5], [3.0, 4.0]], capture.keypoints[i]])
        records.append((capture.image_ids[i], qvec_of(R), t, capture.camera_of_view[i],
                        capture.names[i], xys, ids))
    tracks = {j: [] for j in range(len(capture.points))}
    for image_id, *_, ids in records:
        for index, point_id in enumerate(ids):
            if point_id >= 0:
                tracks[int((point_id - 1000) // 7)].append((image_id, index))
    if fmt == "bin":
        blob = struct.pack("<Q", len(capture.cameras))
        for camera_id, model, width, height, params in capture.cameras:
            blob += struct.pack("<iiQQ", camera_id, MODEL_IDS.get(model, model), width, height)
            blob += struct.pack(f"<{len(params)}d", *params)
        (folder / "cameras.bin").write_bytes(blob)
        blob = struct.pack("<Q", len(records))
        for image_id, qvec, tvec, camera_id, name, xys, ids in records:
            blob += struct.pack("<i4d3di", image_id, *qvec, *tvec, camera_id)
            blob += name.encode() + b"\0" + struct.pack("<Q", len(ids))
            for (x, y), point_id in zip(xys, ids):
                blob += struct.pack("<ddq", x, y, point_id)
        (folder / "images.bin").write_bytes(blob)
        blob = struct.pack("<Q", len(capture.points))
        for j, (point_id, xyz) in enumerate(zip(capture.point_ids, capture.points)):
            blob += struct.pack("<Q3d3Bd", point_id, *xyz, 200, 100, 50, 0.5)
            blob += struct.pack("<Q", len(tracks[j]))
            blob += b"".join(struct.pack("<ii", *entry) for entry in tracks[j])
        (folder / "points3D.bin").write_bytes(blob)
        return
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    lines += [" ".join(map(repr, (camera_id, model, width, height, *params))).replace("'", "")
              for camera_id, model, width, height, params in capture.cameras]
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:"]
    for image_id, qvec, tvec, camera_id, name, xys, ids in records:
        lines.append(" ".join(map(repr, (image_id, *map(float, qvec), *map(float, tvec),
                                         camera_id))) + f" {name}")
        lines.append(" ".join(f"{float(x)!r} {float(y)!r} {int(i)}"
                              for (x, y), i in zip(xys, ids)))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    lines = ["# 3D point list with one line of data per point:"]
    for j, (point_id, xyz) in enumerate(zip(capture.point_ids, capture.points)):
        track = " ".join(f"{a} {b}" for a, b in tracks[j])
        lines.append(f"{point_id} {' '.join(repr(float(c)) for c in xyz)} 200 100 50 0.5 {track}")
    (folder / "points3D.txt").write_text("\n".join(lines) + "\n")


def write_images(folder: Path, capture: Capture, factor: int = 1, views=None) -> None:
    """PNGs of size (W, H) / factor whose grey level is 10 · (view index + 1)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(len(capture.poses)) if views is None else views:
        pixels = np.full((H // factor, W // factor, 3), 10 * (i + 1), np.uint8)
        Image.fromarray(pixels).save(folder / capture.names[i])


def colmap_folder(root: Path, capture: Capture, fmt: str = "bin") -> Path:
    write_model(root / "sparse" / "0", capture, fmt)
    write_images(root / "images", capture)
    return root


def file_K(fx=FX, fy=FY, cx=CX, cy=CY) -> np.ndarray:
    """The project's K of a COLMAP camera: the principal point half a pixel up and left."""
    return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])


# --- conventions -------------------------------------------------------------------------------

def test_quaternion_convention_hand_worked():
    """qvec (cos 45°, 0, sin 45°, 0) is world -> camera R = 90° about y:
    R = [[0, 0, 1], [0, 1, 0], [−1, 0, 0]]; with t = (0, 0, 2) the world origin is 2 in front
    of the camera, whose centre is −Rᵀt = (2, 0, 0) and whose forward axis Rᵀ·ẑ = (−1, 0, 0)."""
    s = math.sqrt(0.5)
    pose = camera_to_world([s, 0.0, s, 0.0], [0.0, 0.0, 2.0])
    np.testing.assert_allclose(pose[:3, :3], [[0, 0, -1], [0, 1, 0], [1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 3], [2, 0, 0], atol=1e-12)
    # an unnormalised qvec is the same rotation
    np.testing.assert_allclose(camera_to_world([2 * s, 0, 2 * s, 0], [0, 0, 2]), pose, atol=1e-12)


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_poses_and_intrinsics(tmp_path, fmt):
    """The loaded c2w are the fixture's; K is COLMAP's with cx, cy − ½; and every keypoint
    the files hold is where the loaded camera projects its point, half a pixel up-left."""
    capture = object_capture()
    scene = load_colmap(colmap_folder(tmp_path, capture, fmt), split="all", scene_model="object")
    assert scene.scene_model is None and scene.data_from_world is None
    np.testing.assert_allclose(scene.poses, capture.poses, atol=1e-6)
    np.testing.assert_allclose(scene.intrinsics, file_K(), atol=1e-6)
    assert scene.view_intrinsics is None
    for i in range(scene.n_views):
        w2c = np.linalg.inv(scene.poses[i].astype(np.float64))
        cam = capture.points[capture.observed[i]] @ w2c[:3, :3].T + w2c[:3, 3]
        pixels = cam @ scene.intrinsics.astype(np.float64).T
        np.testing.assert_allclose(pixels[:, :2] / pixels[:, 2:], capture.keypoints[i] - 0.5,
                                   atol=1e-4)


def test_simple_pinhole_and_per_view_cameras(tmp_path):
    capture = object_capture()
    capture.cameras.append((7, "SIMPLE_PINHOLE", W, H, [20.0, 8.0, 6.0]))
    capture.camera_of_view = [7 if i % 2 else 1 for i in range(10)]
    scene = load_colmap(colmap_folder(tmp_path, capture), split="all")
    np.testing.assert_allclose(scene.view_intrinsics[1], file_K(20, 20, 8, 6), atol=1e-6)
    np.testing.assert_allclose(scene.view_intrinsics[0], file_K(), atol=1e-6)
    np.testing.assert_allclose(scene.intrinsics, file_K(), atol=1e-6)
    # a forward capture's NDC comes from view 0's camera whichever split is loaded
    capture = forward_capture()
    capture.cameras.append((7, "SIMPLE_PINHOLE", W, H, [20.0, 8.0, 6.0]))
    capture.camera_of_view = [7 if i % 2 else 1 for i in range(10)]
    root = colmap_folder(tmp_path / "forward", capture)
    train, test = load_colmap(root), load_colmap(root, split="test")
    assert train.scene_model == test.scene_model
    np.testing.assert_allclose(train.scene_model.ndc_scale, [2 * FX / W, 2 * FY / H], rtol=1e-6)
    np.testing.assert_allclose(train.intrinsics, file_K(20, 20, 8, 6), atol=1e-6)  # view 1's


def test_the_split_and_names(tmp_path):
    """LLFF's rule over the views sorted by name (the files list them in reverse)."""
    root = colmap_folder(tmp_path, object_capture())
    train = load_colmap(root, scene_model="object")
    test = load_colmap(root, split="test", scene_model="object")
    assert test.names == ["frame_000", "frame_008"]
    assert train.names == [f"frame_{i:03d}" for i in range(10) if i % 8]
    np.testing.assert_allclose(test.images[1], 90 / 255, atol=1e-6)  # view 8's grey
    np.testing.assert_allclose(train.images[0], 20 / 255, atol=1e-6)  # view 1's
    np.testing.assert_allclose(train.poses[0], object_capture().poses[1], atol=1e-6)
    assert train.progress_views == 1 and train.images.shape == (8, H, W, 3)
    with pytest.raises(UserError, match="val"):
        load_colmap(root, split="val")


def test_depth_bounds_from_the_observed_points(tmp_path):
    """Per view the 1st / 99th percentiles of the observed points' z-depths (each view sees a
    random 70 % of the cloud, so all points would give other numbers); the object scene's
    near/far are 0.9 × the least near and 1.1 × the largest far."""
    capture = object_capture()
    scene = load_colmap(colmap_folder(tmp_path, capture, "txt"), split="all", scene_model="object")
    expected = np.array([np.percentile(capture.depths(i), [1, 99]) for i in range(10)])
    np.testing.assert_allclose(scene.depth_bounds, expected, rtol=1e-5)
    assert scene.near == pytest.approx(0.9 * expected[:, 0].min(), rel=1e-6)
    assert scene.far == pytest.approx(1.1 * expected[:, 1].max(), rel=1e-6)
    all_points = np.percentile((capture.points - capture.poses[0][:3, 3])
                               @ capture.poses[0][:3, 2], [1, 99])
    assert not np.allclose(all_points, expected[0], rtol=1e-3)


def test_a_view_without_points_takes_the_others_extremes():
    """Cameras at distance √17 from the origin, looking at it: view 0 sees the origin and
    (0, 0, 1), view 1 nothing, view 2 the origin and a point behind it (ignored)."""
    poses = object_capture(3).poses
    behind = 1.5 * poses[2][:3, 3]  # on the camera's axis, half its distance behind it
    observed = [np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.zeros((0, 3)),
                np.array([[0.0, 0.0, 0.0], behind])]
    bounds = depth_bounds(poses, observed)
    np.testing.assert_allclose(bounds[2], [math.sqrt(17)] * 2, rtol=1e-12)
    assert bounds[1].tolist() == [bounds[[0, 2], 0].min(), bounds[[0, 2], 1].max()]
    with pytest.raises(UserError, match="points3D.bin: no image observes"):
        depth_bounds(poses, [np.zeros((0, 3))] * 3, "points3D.bin")


def test_forward_capture_gets_the_forward_scene_model(tmp_path):
    capture = forward_capture()
    scene = load_colmap(colmap_folder(tmp_path, capture), split="all")
    assert scene.scene_model.kind == FORWARD and (scene.near, scene.far) == (0.0, 1.0)
    np.testing.assert_allclose(pose_to_data_frame(scene.poses, scene.data_from_world),
                               capture.poses, atol=1e-5)
    # cameras around an object whose views show no uniform background: a place, unbounded
    # (its flat grey views are not the black background); asked for, an object in its box
    root = colmap_folder(tmp_path / "object", object_capture())
    assert load_colmap(root).scene_model.kind == "unbounded"
    object_scene = load_colmap(root, scene_model="object")
    assert object_scene.scene_model is None and object_scene.bounds is None


def test_the_forward_rule_is_45_degrees_from_the_mean():
    def fan(degrees):  # two cameras yawed ±degrees about y
        return np.stack([look_at(np.zeros(3), [math.sin(a), 0, math.cos(a)], [0, 1, 0])
                         for a in (math.radians(degrees), -math.radians(degrees))])

    assert is_forward_facing(fan(44.0)) and not is_forward_facing(fan(46.0))
    assert not is_forward_facing(object_capture().poses)


def test_text_and_binary_give_the_same_scene(tmp_path):
    capture = forward_capture()
    scenes = [load_colmap(colmap_folder(tmp_path / fmt, capture, fmt), split="all")
              for fmt in ("bin", "txt")]
    for key in ("images", "poses", "intrinsics", "depth_bounds", "data_from_world"):
        np.testing.assert_array_equal(getattr(scenes[0], key), getattr(scenes[1], key))
    assert scenes[0].names == scenes[1].names and scenes[0].scene_model == scenes[1].scene_model


def test_binary_wins_when_both_formats_exist(tmp_path):
    capture = object_capture()
    root = colmap_folder(tmp_path, capture, "bin")
    capture.cameras = [(1, "PINHOLE", W, H, [30.0, 30.0, CX, CY])]
    write_model(root / "sparse" / "0", capture, "txt")
    assert load_colmap(root).intrinsics[0, 0] == pytest.approx(FX)
    for stem in ("cameras", "images", "points3D"):
        (root / "sparse" / "0" / f"{stem}.bin").unlink()
    assert load_colmap(root).intrinsics[0, 0] == pytest.approx(30.0)


def test_downscale_reads_images_n_or_resizes(tmp_path):
    capture = object_capture()
    root = colmap_folder(tmp_path, capture)
    half_K = [[FX / 2, 0, CX / 2 - 0.5], [0, FY / 2, CY / 2 - 0.5], [0, 0, 1]]
    # images/ resized: a 2×2 box filter of a random picture
    pixels = np.random.default_rng(3).integers(0, 256, (H, W, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(root / "images" / capture.names[0])
    resized = load_colmap(root, split="test", downscale=2)
    assert resized.images.shape == (2, H // 2, W // 2, 3)
    blocks = pixels.reshape(H // 2, 2, W // 2, 2, 3).mean(axis=(1, 3)) / 255
    np.testing.assert_allclose(resized.images[0], blocks, atol=1e-5)
    np.testing.assert_allclose(resized.intrinsics, half_K, atol=1e-6)
    # images_2/ wins when present, found by stem whatever its suffix (LLFF's minify: PNGs)
    write_images(root / "images_2", capture, factor=2)
    (root / "images_2" / capture.names[8]).unlink()
    Image.fromarray(np.full((H // 2, W // 2, 3), 7, np.uint8)).save(root / "images_2" /
                                                                    "frame_008.jpg")
    chosen = load_colmap(root, split="test", downscale=2)
    np.testing.assert_allclose(chosen.images[0], 10 / 255, atol=1e-6)
    np.testing.assert_allclose(chosen.images[1], 7 / 255, atol=0.02)  # the .jpg of frame_008
    np.testing.assert_allclose(chosen.intrinsics, half_K, atol=1e-6)


def test_is_colmap_folder(tmp_path):
    capture = object_capture()
    root = colmap_folder(tmp_path / "a", capture, "txt")
    assert is_colmap_folder(root)
    (root / "sparse" / "0" / "images.txt").unlink()
    assert not is_colmap_folder(root)
    undistorted = tmp_path / "dense"  # image_undistorter's layout: the model in sparse/ itself
    write_model(undistorted / "sparse", capture, "bin")
    assert not is_colmap_folder(undistorted)
    write_images(undistorted / "images", capture)
    assert is_colmap_folder(undistorted)
    assert load_colmap(undistorted, split="all").n_views == 10
    assert not is_colmap_folder(tmp_path / "missing")


# --- camera models -----------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_simple_radial_refused_unless_its_k_is_zero(tmp_path, fmt):
    capture = object_capture()
    capture.cameras = [(1, "SIMPLE_RADIAL", W, H, [FX, CX, CY, 0.01])]
    root = colmap_folder(tmp_path / "distorted", capture, fmt)
    with pytest.raises(UserError) as error:
        load_colmap(root)
    message = str(error.value)
    for words in (f"cameras.{fmt}", "SIMPLE_RADIAL", "camera 1", "undistort first",
                  "image_undistorter", "nerf-train undistort COLMAP_DIR --out"):
        assert words in message, message
    assert "\n" not in message
    capture.cameras = [(1, "SIMPLE_RADIAL", W, H, [FX, CX, CY, 0.0])]
    scene = load_colmap(colmap_folder(tmp_path / "zero", capture, fmt))
    np.testing.assert_allclose(scene.intrinsics, file_K(FX, FX), atol=1e-6)


@pytest.mark.parametrize("model, params, accepted", [
    ("OPENCV", [FX, FY, CX, CY, 0.0, 0.0, 0.0, 0.0], True),
    ("OPENCV", [FX, FY, CX, CY, 0.0, 0.0, 1e-4, 0.0], False),
    ("RADIAL", [FX, CX, CY, 0.0, -0.2], False),
    ("OPENCV_FISHEYE", [FX, FY, CX, CY, 0.0, 0.0, 0.0, 0.0], False),  # still equidistant
])
def test_other_distorted_models(tmp_path, model, params, accepted):
    capture = object_capture()
    capture.cameras = [(1, model, W, H, params)]
    root = colmap_folder(tmp_path, capture)
    if accepted:
        np.testing.assert_allclose(load_colmap(root).intrinsics, file_K(), atol=1e-6)
    else:
        with pytest.raises(UserError, match=f"{model}.*undistort first"):
            load_colmap(root)


def test_unknown_camera_models_are_refused_by_name(tmp_path):
    capture = object_capture()
    capture.cameras = [(3, 99, W, H, [FX, FY, CX, CY])]
    capture.camera_of_view = [3] * 10
    with pytest.raises(UserError, match=r"cameras\.bin: camera 3 has the unknown camera model "
                                        r"id 99"):
        load_colmap(colmap_folder(tmp_path / "bin", capture, "bin"))
    capture.cameras = [(3, "PINHOLE_DELUXE", W, H, [FX, FY, CX, CY])]
    with pytest.raises(UserError, match=r"cameras\.txt: line 3: .*'PINHOLE_DELUXE'"):
        load_colmap(colmap_folder(tmp_path / "txt", capture, "txt"))


# --- bad inputs --------------------------------------------------------------------------------

def test_missing_image_file(tmp_path):
    root = colmap_folder(tmp_path, object_capture())
    (root / "images" / "frame_004.png").unlink()
    with pytest.raises(UserError, match=r"images/frame_004\.png: no such image"):
        load_colmap(root)


def test_no_registered_images(tmp_path):
    capture = object_capture()
    for fmt in ("bin", "txt"):
        write_model(tmp_path / fmt / "sparse" / "0", capture, fmt, views=[])
        write_images(tmp_path / fmt / "images", capture)
        with pytest.raises(UserError, match=rf"images\.{fmt}: no registered images"):
            load_colmap(tmp_path / fmt)


def test_mixed_image_sizes(tmp_path):
    capture = object_capture()
    root = colmap_folder(tmp_path, capture)
    Image.fromarray(np.zeros((H + 2, W, 3), np.uint8)).save(root / "images" / "frame_005.png")
    with pytest.raises(UserError, match=r"frame_005\.png: 16x14 pixels, .*one size for all"):
        load_colmap(root)


def test_wrong_aspect_ratio(tmp_path):
    capture = object_capture()
    capture.cameras = [(1, "PINHOLE", 2 * W, H, [FX, FY, CX, CY])]
    with pytest.raises(UserError, match="aspect ratio of camera 1's 32x12"):
        load_colmap(colmap_folder(tmp_path, capture))


@pytest.mark.parametrize("stem, cut, words", [
    ("cameras", -4, "cameras.bin: truncated in camera 1's parameters"),
    ("images", -30, "images.bin: truncated in image"),
    ("points3D", -1, "points3D.bin: truncated in point"),
])
def test_truncated_binary_files(tmp_path, stem, cut, words):
    root = colmap_folder(tmp_path, object_capture())
    path = root / "sparse" / "0" / f"{stem}.bin"
    path.write_bytes(path.read_bytes()[:cut])
    with pytest.raises(UserError, match=words.replace(".", r"\.")):
        load_colmap(root)


def test_bytes_after_the_last_record(tmp_path):
    """A count that is too small (or another file's bytes) leaves bytes unread."""
    root = colmap_folder(tmp_path, object_capture())
    path = root / "sparse" / "0" / "images.bin"
    path.write_bytes(path.read_bytes() + b"\0" * 5)
    with pytest.raises(UserError, match=r"images\.bin: 5 bytes after the last record"):
        load_colmap(root)


def test_other_malformed_files(tmp_path):
    root = colmap_folder(tmp_path, object_capture(), "txt")
    model = root / "sparse" / "0"
    (model / "cameras.bin").write_bytes(open(model / "cameras.txt", "rb").read()[:30])
    with pytest.raises(UserError, match=r"cameras\.bin: "):
        load_colmap(root)
    (model / "cameras.bin").unlink()
    text = (model / "images.txt").read_text().splitlines()
    text[2] = text[2] + " 1.0"  # a POINTS2D line that is not triples
    (model / "images.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(UserError, match=r"images\.txt: line 3: .*triples"):
        read_model(model)
    (model / "images.txt").write_text("1 1 0 0 0 0 0 zero 1 a.png\n\n")
    with pytest.raises(UserError, match=r"images\.txt: line 1: 'zero' is not a number"):
        read_model(model)
    (model / "images.txt").write_text("1 1 0 0 0 0 0 0 5 a.png\n\n")
    with pytest.raises(UserError, match=r"images\.txt: image 1 \(a\.png\) uses camera 5"):
        read_model(model)
    (model / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    (model / "points3D.txt").unlink()
    (root / "images" / "a.png").symlink_to(root / "images" / "frame_000.png")
    with pytest.raises(UserError, match="no points3D.bin or points3D.txt"):
        load_colmap(root)
    (model / "points3D.txt").write_text("1 0 0 5\n")
    with pytest.raises(UserError, match=r"points3D\.txt: line 1: expected POINT3D_ID"):
        load_colmap(root)

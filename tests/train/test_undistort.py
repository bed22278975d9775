"""`nerf-train undistort` (train/undistort_command.py): a hand-made COLMAP folder with a
SIMPLE_RADIAL camera (COLMAP's default), and a nerfstudio transforms.json with an OPENCV lens,
become pinhole views that the scene loader reads, a point's image moving to where the pinhole
camera projects it; and the bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from export.format.errors import UserError
from tests.train.test_colmap import forward_capture, write_model
from train.colmap import load_colmap
from train.colmap_files import read_model

pycolmap = pytest.importorskip("pycolmap", reason="pycolmap is not installed (the [train] extra)")

W, H, F, CX, CY, K = 64, 48, 56.0, 32.0, 24.0, 0.3
"""The distorted camera: SIMPLE_RADIAL f, cx, cy (image-plane coordinates), k."""
DOT = np.array([0.4, 0.3])
"""Where view 0 sees the dot, in normalised camera coordinates (x/z, y/z): far enough off the
centre that the distortion moves it by ~1.7 px."""


def blob(u: float, v: float) -> np.ndarray:
    """[H, W, 3] uint8: a Gaussian dot centred at image-plane (u, v) on a dark grey ground."""
    x, y = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)  # pixel centres
    dot = np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * 1.5 ** 2))
    return np.repeat((30 + 200 * dot)[..., None], 3, axis=2).round().astype(np.uint8)


def centroid(pixels: np.ndarray) -> np.ndarray:
    """Image-plane (u, v) of the dot: the brightness-weighted mean above the ground."""
    weight = np.clip(pixels[..., 0].astype(np.float64) - 30.0, 0.0, None)
    weight[weight < 20] = 0.0  # the ground and the resampler's faint edges
    y, x = np.nonzero(weight)
    w = weight[y, x]
    return np.array([(x + 0.5) @ w, (y + 0.5) @ w]) / w.sum()


def distorted_folder(root):
    capture = forward_capture()
    capture.cameras = [(1, "SIMPLE_RADIAL", W, H, [F, CX, CY, K])]
    write_model(root / "sparse" / "0", capture, "bin")
    (root / "images").mkdir(parents=True)
    r2 = DOT @ DOT
    u, v = F * DOT * (1 + K * r2) + [CX, CY]  # SIMPLE_RADIAL's projection
    for i, name in enumerate(capture.names):
        Image.fromarray(blob(u, v) if i == 0 else blob(CX, CY)).save(root / "images" / name)
    return root, capture


def test_a_distorted_capture_becomes_pinhole_views_the_loader_reads(tmp_path, capsys):
    from train import cli

    source, capture = distorted_folder(tmp_path / "capture")
    out = tmp_path / "pinhole"
    assert cli.main(["undistort", str(source), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "10 images; camera(s) 1 SIMPLE_RADIAL -> PINHOLE" in printed, printed
    assert f"next: nerf-train scene {out}" in printed
    assert sorted(p.name for p in out.iterdir()) == ["images", "sparse"]

    model = read_model(out / "sparse" / "0")
    (camera,) = model.cameras.values()
    assert camera.model == "PINHOLE"
    fx, fy, cx, cy = camera.params
    found = centroid(np.asarray(Image.open(out / "images" / capture.names[0])))
    pinhole = np.array([fx, fy]) * DOT + [cx, cy]  # where a pinhole camera sees the dot
    np.testing.assert_allclose(found, pinhole, atol=0.3)
    original = np.array([F, F]) * DOT * (1 + K * DOT @ DOT) + [CX, CY]
    assert np.linalg.norm(original - pinhole) > 1.0  # the check sees undistortion

    scene = load_colmap(out, split="all")  # the loader takes it: a pinhole, the same poses
    np.testing.assert_allclose(scene.intrinsics[0, 0], fx, rtol=1e-6)
    assert scene.n_views == 10


def test_bad_inputs_are_one_line_and_write_nothing(tmp_path, capsys, battery):
    from train import cli

    source, capture = distorted_folder(tmp_path / "capture")
    out = tmp_path / "out"

    def refused(argv, *words):
        battery.refused(capsys, lambda: cli.main(["undistort", *argv]), *words)
        assert not out.exists()

    refused([str(tmp_path / "nowhere"), "--out", str(out)], "not a COLMAP folder")
    (source / "images" / capture.names[5]).write_bytes(b"not a picture")
    refused([str(source), "--out", str(out)], capture.names[5], "cannot be read")
    (source / "images" / capture.names[3]).unlink()
    refused([str(source), "--out", str(out)], capture.names[3], "missing")
    pinhole, pinhole_capture = distorted_folder(tmp_path / "pinhole")
    pinhole_capture.cameras = [(1, "PINHOLE", W, H, [F, F, CX, CY])]
    write_model(pinhole / "sparse" / "0", pinhole_capture, "bin")
    refused([str(pinhole), "--out", str(out)], "no distortion", "PINHOLE")
    out.write_text("a file")
    battery.refused(capsys, lambda: cli.main(["undistort", str(pinhole), "--out", str(out)]),
                    "is a file")
    out.unlink()
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    battery.refused(capsys, lambda: cli.main(["undistort", str(pinhole), "--out", str(out)]),
                    "not empty")
    assert (out / "keep.txt").read_text() == "mine"


# ---------------------------------------------------------------------------------------------
# a nerfstudio transforms.json (ns-process-data writes OPENCV cameras with k1, k2, p1, p2)

LENS = {"k1": 0.3, "k2": 0.05, "p1": 0.004, "p2": -0.003}
"""OPENCV distortion of the transforms.json camera."""
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_projection(point: np.ndarray) -> np.ndarray:
    """Image-plane (u, v) of normalised camera coordinates `point` through the OPENCV lens."""
    x, y = point
    r2 = x * x + y * y
    radial = 1 + LENS["k1"] * r2 + LENS["k2"] * r2 * r2
    xd = x * radial + 2 * LENS["p1"] * x * y + LENS["p2"] * (r2 + 2 * x * x)
    yd = y * radial + LENS["p1"] * (r2 + 2 * y * y) + 2 * LENS["p2"] * x * y
    return np.array([F * xd + CX, F * yd + CY])


def distorted_transforms(root, **lens):
    """A nerfstudio-style capture: transforms.json (OPENCV, the frames' own keys, split lists,
    nerfstudio's extra keys) beside images/; frame 0 sees the dot at DOT."""
    capture = forward_capture()
    (root / "images").mkdir(parents=True)
    u, v = opencv_projection(DOT)
    frames = []
    for i, pose in enumerate(capture.poses):
        name = f"images/frame_{i:05d}.png"
        Image.fromarray(blob(u, v) if i == 0 else blob(CX, CY)).save(root / name)
        frames.append({"file_path": name, "transform_matrix": (pose @ GL_FROM_CV).tolist(),
                       "colmap_im_id": i + 1})
    (root / "sparse_pc.ply").write_text("ply\n")  # nerfstudio's sparse points, copied along
    meta = {"camera_model": "OPENCV", "fl_x": F, "fl_y": F, "cx": CX, "cy": CY, "w": W, "h": H,
            **{**LENS, **lens}, "frames": frames, "applied_transform": np.eye(4)[:3].tolist(),
            "ply_file_path": "sparse_pc.ply",
            "train_filenames": [f["file_path"] for i, f in enumerate(frames) if i % 8],
            "test_filenames": [f["file_path"] for i, f in enumerate(frames) if not i % 8]}
    path = root / "transforms.json"
    path.write_text(json.dumps(meta, indent=2))
    return path, meta


def test_a_distorted_transforms_json_becomes_pinhole_frames_in_its_own_frame(tmp_path, capsys):
    from train import cli
    from train.data import load_scene

    source, meta = distorted_transforms(tmp_path / "capture")
    with pytest.raises(UserError, match=f"nerf-train undistort {source}"):
        load_scene(source)  # the loader names the command
    out = tmp_path / "pinhole"
    assert cli.main(["undistort", str(source), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "10 images; OPENCV -> PINHOLE" in printed, printed
    assert f"next: nerf-train scene {out}" in printed
    assert sorted(p.name for p in out.iterdir()) == ["images", "sparse_pc.ply",
                                                      "transforms.json"]

    written = json.loads((out / "transforms.json").read_text())
    assert written["camera_model"] == "PINHOLE"
    assert not set(LENS) & set(written), "the distortion keys are gone"
    for key in ("applied_transform", "train_filenames", "test_filenames", "ply_file_path"):
        assert written[key] == meta[key]  # the file's frame, split and extras as they were
    for before, after in zip(meta["frames"], written["frames"]):
        assert after["transform_matrix"] == before["transform_matrix"]
        assert after["file_path"] == before["file_path"]
        assert after["colmap_im_id"] == before["colmap_im_id"]
    fx, fy, cx, cy = (written[k] for k in ("fl_x", "fl_y", "cx", "cy"))
    found = centroid(np.asarray(Image.open(out / meta["frames"][0]["file_path"])))
    pinhole = np.array([fx, fy]) * DOT + [cx, cy]  # where the pinhole camera sees the dot
    np.testing.assert_allclose(found, pinhole, atol=0.3)
    assert np.linalg.norm(opencv_projection(DOT) - pinhole) > 1.0  # undistortion is seen

    scene = load_scene(out / "transforms.json", split="all")  # the loader takes it
    assert scene.n_views == 10
    assert (scene.W, scene.H) == (written["w"], written["h"])


def test_bad_transforms_are_one_line_and_write_nothing(tmp_path, capsys, battery):
    from train import cli

    out = tmp_path / "out"

    def refused(source, *words):
        battery.refused(capsys, lambda: cli.main(["undistort", str(source), "--out", str(out)]),
                        *words)
        assert not out.exists()

    source, _ = distorted_transforms(tmp_path / "k4", k4=0.01)
    refused(source, str(source), "k4", "OPENCV")
    source, _ = distorted_transforms(tmp_path / "pinhole", k1=0.0, k2=0.0, p1=0.0, p2=0.0)
    refused(source, "no distortion", "reads it as it is")
    source, meta = distorted_transforms(tmp_path / "fisheye")
    meta["camera_model"] = "EQUIRECTANGULAR"
    source.write_text(json.dumps(meta))
    refused(source, "EQUIRECTANGULAR")
    source, meta = distorted_transforms(tmp_path / "outside")
    meta["frames"][2]["file_path"] = str((tmp_path / "k4" / "images" / "frame_00002.png"))
    source.write_text(json.dumps(meta))
    refused(source, "frame 2", "outside")
    synthetic = tmp_path / "synthetic"
    synthetic.mkdir()
    (synthetic / "transforms_train.json").write_text(json.dumps(meta))
    refused(synthetic, "nerf_synthetic")


def test_a_fisheye_transforms_json_and_what_is_left_out(tmp_path, capsys):
    """OPENCV_FISHEYE (k1 … k4 on the angle, as OpenCV's fisheye model) goes to COLMAP's model
    of that name; a frame's mask_path (an image of the distorted view) is left out, said so."""
    from train import cli

    source, meta = distorted_transforms(tmp_path / "capture")
    fisheye = {"k1": 0.2, "k2": 0.02, "k3": 0.0, "k4": 0.0}
    x, y = DOT
    r = np.hypot(x, y)
    theta = np.arctan(r)
    theta_d = theta * (1 + fisheye["k1"] * theta ** 2 + fisheye["k2"] * theta ** 4)
    u, v = F * DOT * theta_d / r + [CX, CY]
    Image.fromarray(blob(u, v)).save(source.parent / meta["frames"][0]["file_path"])
    for key in LENS:
        del meta[key]
    meta.update(camera_model="OPENCV_FISHEYE", **fisheye)
    meta["frames"][3]["mask_path"] = "masks/frame_00003.png"
    source.write_text(json.dumps(meta))
    out = tmp_path / "pinhole"
    assert cli.main(["undistort", str(source), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "OPENCV_FISHEYE -> PINHOLE" in printed and "left out mask_path" in printed, printed
    written = json.loads((out / "transforms.json").read_text())
    assert "mask_path" not in written["frames"][3]
    found = centroid(np.asarray(Image.open(out / meta["frames"][0]["file_path"])))
    pinhole = np.array([written["fl_x"], written["fl_y"]]) * DOT + [written["cx"], written["cy"]]
    np.testing.assert_allclose(found, pinhole, atol=0.3)
    assert np.linalg.norm(np.array([u, v]) - pinhole) > 1.0

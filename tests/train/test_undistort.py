"""`nerf-train undistort` (train/undistort_command.py): a hand-made COLMAP folder with a
SIMPLE_RADIAL camera (COLMAP's default) becomes pinhole views that the scene loader reads, a
point's image moving to where the pinhole camera projects it; and the bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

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

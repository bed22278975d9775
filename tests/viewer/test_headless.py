"""Headless nerf-view on really exported models: renders against `nerf-train render` of the same
checkpoint and poses, the image model against ImageMLP.forward_coords, turntables, PNG folders
and the headless error cases (exit code 2, one line on stderr)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from export.onnx_export import export_checkpoint
from export.format.errors import UserError
from export.format.runtime import open_model
from train import cli as train_cli
from train.checkpoint import save_checkpoint
from train.data import save_course_npz
from train.fit_image import pixel_coordinates
from train.render import render_view
from train.models import ImageMLP, ImageMLPConfig, NerfConfig, NerfMLP
from train.procedural import (FAR, NEAR, make_procedural_scene, procedural_intrinsics,
                              procedural_poses)
from viewer import cli
from viewer.headless import check_video_output
from viewer.image_view import grid_coords, render_image
from viewer.pipeline import to_uint8

REPO = Path(__file__).resolve().parents[2]
RENDER_ATOL = 1e-4  # per pixel, rgb / depth / opacity, rtol 0 (the bound)
IMAGE_ATOL = 1e-5
SIZE, SAMPLES = 24, 32


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    """A small random NeRF (width 32, the course encodings L = 10 / 4) and a small image MLP,
    saved as checkpoints and exported (a few seconds each), plus a 3-view poses file with
    images (the procedural scene at 24×24)."""
    folder = tmp_path_factory.mktemp("viewer-models")
    torch.manual_seed(0)
    nerf = NerfMLP(NerfConfig(width=32, color_width=16))
    render_config = {"near": NEAR, "far": FAR, "n_samples": SAMPLES, "height": SIZE,
                     "width": SIZE, "intrinsics": procedural_intrinsics(SIZE).tolist(),
                     "poses": procedural_poses(4, seed=1).tolist(), "scene_center": [0, 0, 0],
                     "scene_radius": 1.344, "background": [0.0, 0.0, 0.0]}
    save_checkpoint(folder / "scene.pt", kind="nerf", model=nerf, render_config=render_config,
                    iteration=0)
    image = ImageMLP(ImageMLPConfig(num_frequencies=4, filter_size=16))
    save_checkpoint(folder / "image.pt", kind="image", model=image,
                    render_config={"image_size": [12, 16]}, iteration=0)
    for name in ("scene", "image"):
        export_checkpoint(folder / f"{name}.pt", folder / f"{name}.onnx")
    save_course_npz(make_procedural_scene(size=SIZE, views=3), folder / "poses.npz")
    return {"scene": folder / "scene.onnx", "scene_pt": folder / "scene.pt",
            "image": folder / "image.onnx", "image_pt": folder / "image.pt",
            "poses": folder / "poses.npz", "nerf": nerf, "image_model": image}


def view(argv) -> int:
    return cli.main([str(a) for a in argv])


def psnr_lines(text: str) -> list[float]:
    return [float(v) for v in re.findall(r"view \d+: PSNR ([\d.]+) dB", text)]


def test_poses_npz_matches_nerf_train_render(models, tmp_path, capsys):
    reference = tmp_path / "torch.npz"
    assert train_cli.main(["render", str(models["scene_pt"]), "--poses", str(models["poses"]),
                           "--out", str(reference), "--quiet"]) == 0
    torch_psnr = psnr_lines(capsys.readouterr().out)
    ours = tmp_path / "view.npz"
    assert view([models["scene"], "--headless", "--poses", models["poses"], "--out", ours,
                 "--quiet"]) == 0
    view_psnr = psnr_lines(capsys.readouterr().out)
    with np.load(ours) as got, np.load(reference) as want:
        assert set(got.files) == set(want.files)
        for key in ("images", "depth", "opacity"):
            assert got[key].dtype == np.float32 and got[key].shape == want[key].shape, key
            np.testing.assert_allclose(got[key], want[key], atol=RENDER_ATOL, rtol=0, err_msg=key)
        np.testing.assert_array_equal(got["poses"], want["poses"])
        np.testing.assert_allclose(got["intrinsics"], want["intrinsics"], rtol=1e-7)
        with np.load(models["poses"]) as source:  # written as read: the file's convention
            np.testing.assert_allclose(got["intrinsics"], source["intrinsics"], rtol=1e-7, atol=0)
        opacity = got["opacity"]
    # non-trivial density, or the comparison would prove little
    assert ((opacity > 0.05) & (opacity < 0.95)).mean() > 0.1
    assert len(view_psnr) == 3 and view_psnr == pytest.approx(torch_psnr, abs=0.01)


def test_single_frame_defaults_to_the_first_training_pose(models, tmp_path, capsys):
    out = tmp_path / "frame.png"
    assert view([models["scene"], "--headless", "--out", out]) == 0
    assert "32 samples/pixel" in capsys.readouterr().out
    metadata = open_model(models["scene"]).metadata
    ref = render_view(models["nerf"], np.asarray(metadata["poses"][0]), metadata["intrinsics"],
                      SIZE, SIZE, NEAR, FAR, SAMPLES)
    png = np.asarray(Image.open(out)).astype(int)
    assert png.shape == (SIZE, SIZE, 3)
    assert np.abs(png - to_uint8(ref.rgb.numpy()).astype(int)).max() <= 1  # black background


def test_orbit_options_move_the_camera(models, tmp_path):
    first, moved = tmp_path / "first.png", tmp_path / "moved.png"
    assert view([models["scene"], "--headless", "--out", first, "--width", 16]) == 0
    assert view([models["scene"], "--headless", "--out", moved, "--width", 16,
                 "--azimuth", 100, "--elevation", 10, "--radius", 1.6]) == 0
    a, b = (np.asarray(Image.open(p)).astype(int) for p in (first, moved))
    assert a.shape == b.shape == (16, 16, 3)  # --width alone keeps the model's aspect
    assert np.abs(a - b).mean() > 2


def test_poses_to_a_folder_writes_one_png_per_view(models, tmp_path, capsys):
    out = tmp_path / "renders"
    out.mkdir()  # an earlier run's six views: the three beyond this run's go, notes.txt stays
    for name in [f"view_{i:03d}.png" for i in range(6)] + ["notes.txt"]:
        (out / name).write_bytes(b"earlier")
    assert view([models["scene"], "--headless", "--poses", models["poses"], "--out", out,
                 "--quiet"]) == 0
    assert len(psnr_lines(capsys.readouterr().out)) == 3
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "view_000.png",
                                                     "view_001.png", "view_002.png"]
    assert Image.open(out / "view_001.png").size == (SIZE, SIZE)


def test_turntable_gif_has_n_frames(models, tmp_path):
    out = tmp_path / "orbit.gif"
    assert view([models["scene"], "--headless", "--turntable", 5, "--out", out, "--width", 12,
                 "--quiet"]) == 0
    with Image.open(out) as gif:
        assert gif.n_frames == 5 and gif.size == (12, 12)


def _decode_mp4(path: Path) -> tuple[tuple[int, int], int]:
    """((width, height), frames) of an MP4 as ffmpeg decodes it."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    return tuple(meta["size"]), sum(1 for _ in reader)


def test_turntable_mp4_decodes_with_every_frame_and_odd_sizes_padded(models, tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="a declared dependency (pyproject.toml)")
    mp4 = tmp_path / "orbit.MP4"  # the suffix in any case
    assert view([models["scene"], "--headless", "--turntable", 6, "--out", mp4, "--width", 13,
                 "--quiet"]) == 0  # 13×13: H.264 needs even sizes, padded to 14×14
    assert _decode_mp4(mp4) == ((14, 14), 6)
    assert not mp4.with_suffix(".gif").exists()


def test_mp4_without_its_encoder_is_one_line_before_rendering(models, tmp_path, capsys,
                                                              monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "imageio_ffmpeg" else real(name, *a))
    mp4 = tmp_path / "orbit.mp4"
    assert view([models["scene"], "--headless", "--turntable", 2, "--out", mp4, "--width", 8,
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "imageio-ffmpeg" in err and err.count("\n") == 1, err
    assert list(tmp_path.iterdir()) == []  # neither an .mp4 nor a .gif in its place


def test_image_model_matches_forward_coords_at_any_size(models, tmp_path):
    model = open_model(models["image"])
    rendered = render_image(model, 20, 10)  # neither the fitted 16×12 nor its aspect
    with torch.no_grad():
        want = models["image_model"].forward_coords(pixel_coordinates(10, 20)).numpy()
    np.testing.assert_allclose(rendered.reshape(-1, 3), want, atol=IMAGE_ATOL, rtol=0)
    out = tmp_path / "image.png"
    assert view([models["image"], "--headless", "--out", out, "--width", 20, "--height", 10]) == 0
    np.testing.assert_array_equal(np.asarray(Image.open(out)), to_uint8(rendered))


def test_grid_coords_are_the_fit_grid():
    # up to one float32 ulp: torch.linspace rounds differently in its vectorised part
    np.testing.assert_allclose(grid_coords(17, 10), pixel_coordinates(10, 17).numpy(),
                               atol=6e-8, rtol=0)
    assert grid_coords(17, 10)[0].tolist() == [0, 0] and grid_coords(17, 10)[-1].tolist() == [1, 1]


# --- errors ------------------------------------------------------------------------------------

def assert_one_line_error(capsys, code, fragment):
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("nerf-view: error: "), err
    assert fragment in err, err


@pytest.mark.parametrize("content, fragment", [
    (b"not a zip", "not an npz archive"),
    (None, "no 'poses' array"),
])
def test_unreadable_poses_file(models, tmp_path, capsys, monkeypatch, content, fragment):
    monkeypatch.setattr(sys, "argv", ["nerf-view"])
    bad = tmp_path / "bad.npz"
    if content is None:
        np.savez(bad, images=np.zeros((1, 2, 2, 3), np.float32))
    else:
        bad.write_bytes(content)
    code = view([models["scene"], "--headless", "--poses", bad, "--out", tmp_path / "o.npz"])
    assert_one_line_error(capsys, code, fragment)
    assert not (tmp_path / "o.npz").exists()


def test_image_model_has_no_cameras(models, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["nerf-view"])
    code = view([models["image"], "--headless", "--turntable", 3, "--out", tmp_path / "o.gif"])
    assert_one_line_error(capsys, code, "image model has no cameras")
    code = view([models["image"], "--headless", "--out", tmp_path / "o.png", "--azimuth", 30])
    assert_one_line_error(capsys, code, "--azimuth applies to scene models")


@pytest.mark.parametrize("env", [
    {"MESA_GL_VERSION_OVERRIDE": "3.3"},  # Mesa then refuses a 4.3 context
    {"__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent.json"},  # no EGL driver at all
])
def test_no_opengl_43_context_is_one_line(models, tmp_path, env):
    out = tmp_path / "frame.png"
    result = subprocess.run([sys.executable, "-m", "viewer", str(models["scene"]), "--headless",
                             "--out", str(out)], capture_output=True, text=True, timeout=60,
                            cwd=REPO, env={**os.environ, **env})
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert "OpenGL 4.3" in result.stderr and "compute shaders" in result.stderr
    assert "llvmpipe" in result.stderr
    assert not out.exists()



def test_int8_frame_stays_close_to_the_fp32_frame(models, tmp_path, capsys):
    exact, quantized = tmp_path / "fp32.png", tmp_path / "int8.png"
    assert view([models["scene"], "--headless", "--out", exact]) == 0
    assert view([models["scene"], "--headless", "--out", quantized, "--int8"]) == 0
    a, b = (np.asarray(Image.open(p)).astype(np.float64) / 255 for p in (exact, quantized))
    agreement = 10 * np.log10(1 / max(np.mean((a - b) ** 2), 1e-12))
    print(f"int8 vs fp32 frame: {agreement:.1f} dB")
    # a random NeRF's density is noise, where a 1 % error in σ moves occlusions; a trained
    # course model's int8 frame is 62 dB from its fp32 frame (BENCHMARKS.md)
    assert 25 < agreement < 100  # close, and not the fp32 graph again


def test_bake_caches_next_to_the_model_per_threshold(analytic_models, tmp_path, capsys):
    import shutil

    model = tmp_path / "ball.onnx"
    shutil.copy(analytic_models["scene"], model)
    cache = model.with_name("ball.onnx.occupancy.npz")
    for threshold, bakes in (("1e-4", True), ("1e-4", False), ("0.05", True)):
        assert view([model, "--headless", "--bake", "--bake-threshold", threshold,
                     "--out", tmp_path / "f.png", "--width", 12]) == 0
        out = capsys.readouterr().out
        assert ("baking an occupancy grid" in out) == bakes, out  # cached, unless it changed
        assert cache.is_file()


def test_the_video_suffix_message_fits_turntables_and_camera_paths(tmp_path):
    with pytest.raises(UserError, match=r": a video is written as \.gif or \.mp4, not '\.webm'"):
        check_video_output(tmp_path / "path.webm")

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from train.checkpoint import build_model, load_checkpoint
from train.data import load_scene
from train.fit_scene import train_scene
from train.models import NerfConfig
from train.presets import ScenePreset, get_preset


def small_preset(**changes):
    base = ScenePreset(name="test", model=NerfConfig(width=64, color_width=32), iterations=60,
                       lr=5e-3, n_samples=24, rays_per_batch=512, perturb=True, eval_every=30)
    return base.replace(**changes)


@pytest.fixture(scope="module")
def scene32():
    return load_scene("procedural", size=32)


def test_course_preset_is_the_handout():
    p = get_preset("course")
    assert (p.model.pos_frequencies, p.model.dir_frequencies) == (10, 4)
    assert (p.lr, p.iterations, p.n_samples, p.eval_every) == (5e-4, 3000, 64, 25)
    assert p.rays_per_batch is None and not p.perturb and p.precision == "fp32"
    assert (p.model.width, p.model.depth, p.model.skip) == (256, 8, 5)


def test_short_training_run_improves_held_out_psnr(scene32, tmp_path):
    result = train_scene(scene32, small_preset(), out_dir=tmp_path, progress=False)
    first, last = result.curve[0][1], result.curve[-1][1]
    assert result.curve[0][0] == 0 and result.curve[-1][0] == 60
    assert last >= first + 5.0, result.curve
    assert len(result.per_view) == 5
    payload = load_checkpoint(tmp_path / "checkpoint.pt")
    assert payload["iteration"] == 60 and payload["kind"] == "nerf"
    rc = payload["render_config"]
    assert rc["height"] == rc["width"] == 32 and rc["n_samples"] == 24
    assert len(rc["poses"]) == 95 and rc["holdout"] == [0, 25, 50, 74, 99]
    model = build_model(payload)
    for a, b in zip(model.state_dict().values(), result.model.state_dict().values()):
        assert torch.equal(a, b)


def test_whole_image_step_and_resume(scene32, tmp_path):
    preset = small_preset(rays_per_batch=None, iterations=4, eval_every=2, perturb=False)
    train_scene(scene32, preset, out_dir=tmp_path, progress=False)
    resumed = train_scene(scene32, preset.replace(iterations=6), out_dir=tmp_path,
                          resume=tmp_path / "checkpoint.pt", progress=False)
    assert [it for it, _ in resumed.curve] == [0, 2, 4, 6]
    assert load_checkpoint(tmp_path / "checkpoint.pt")["iteration"] == 6


def test_time_budget_stops_early(scene32):
    result = train_scene(scene32, small_preset(iterations=100_000), time_budget=1.0,
                         progress=False)
    assert result.iteration < 100_000 and result.curve[-1][0] == result.iteration


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "train", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def test_cli_scene_outputs_and_render(tmp_path):
    data = tmp_path / "scene.npz"
    assert _cli("make-scene", data, "--size", 16, "--views", 12).returncode == 0
    out = tmp_path / "run"
    proc = _cli("scene", data, "--iterations", 3, "--eval-every", 3, "--samples", 8,
                "--width", 32, "--rays-per-batch", 64, "--holdout", "0,5", "--out", out,
                "--plot-poses", "--quiet")
    assert proc.returncode == 0, proc.stderr
    for name in ("checkpoint.pt", "psnr.png", "test_view.png", "poses.png", "metrics.json"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"test_psnr", "per_view", "iterations", "seconds", "curve"}
    assert len(metrics["per_view"]) == 2 and metrics["iterations"] == 3

    proc = _cli("render", out / "checkpoint.pt", "--poses", data, "--out", tmp_path / "r.npz",
                "--quiet")
    assert proc.returncode == 0, proc.stderr
    with np.load(tmp_path / "r.npz") as r:
        assert r["images"].shape == (12, 16, 16, 3) and r["images"].dtype == np.float32
        assert r["depth"].shape == r["opacity"].shape == (12, 16, 16)
    assert proc.stdout.count("PSNR") == 13  # 12 views + the mean


@pytest.mark.parametrize("args,message", [
    (["scene", "missing.npz"], "missing.npz"),
    (["scene", "procedural", "--holdout", "500"], "--holdout"),
    (["scene", "procedural", "--samples", "0"], "--samples"),
    (["scene", "procedural", "--preset", "nope"], "--preset"),
    (["render", "nope.pt", "--poses", "x.npz", "--out", "o.npz"], "nope.pt"),
    (["scene", "procedural", "--preset", "fast", "--background-opacity", "-1"],
     "--background-opacity"),
    (["scene", "procedural", "--preset", "fast", "--tv-weight", "-0.1"], "--tv-weight"),
])
def test_cli_bad_input(tmp_path, args, message):
    proc = subprocess.run([sys.executable, "-m", "train", *args, "--out", str(tmp_path / "o")]
                          if args[0] == "scene" else [sys.executable, "-m", "train", *args],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not (tmp_path / "o").exists()


def test_cli_fast_preset_takes_width_and_regulariser_weights(tmp_path):
    """--width sets the fast field's MLP width (its config has no `width`), and the
    background-opacity and TV weights and pixel jitter reach the stored train config (the
    two steps train with all of them)."""
    data = tmp_path / "scene.npz"
    assert _cli("make-scene", data, "--size", 16, "--views", 8).returncode == 0
    out = tmp_path / "fast"
    proc = _cli("scene", data, "--preset", "fast", "--iterations", 2, "--eval-every", 2,
                "--rays-per-batch", 64, "--samples", 16, "--width", 16,
                "--background-opacity", "0.5", "--tv-weight", "0.25", "--pixel-jitter",
                "--out", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    payload = load_checkpoint(out / "checkpoint.pt")
    assert payload["model_config"]["hidden"] == 16
    assert payload["render_config"]["train_config"]["background_opacity"] == 0.5
    assert payload["render_config"]["train_config"]["tv_weight"] == 0.25
    assert payload["render_config"]["train_config"]["pixel_jitter"] is True

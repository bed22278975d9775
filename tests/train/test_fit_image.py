import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from tests import in_process
from train.checkpoint import build_model, load_checkpoint
from train.cli import main
from train.fit_image import ImageFitConfig, fit_image, pixel_coordinates


def high_frequency_image(H=32, W=32):
    y, x = np.mgrid[0:H, 0:W] / np.array([H - 1, W - 1])[:, None, None]
    return np.stack([
        0.5 + 0.5 * np.sin(2 * np.pi * 6 * x),
        0.5 + 0.5 * np.cos(2 * np.pi * 5 * y),
        0.5 + 0.5 * np.sin(2 * np.pi * 4 * (x + y)),
    ], axis=-1).astype(np.float32)


def test_pixel_coordinates_grid():
    coords = pixel_coordinates(3, 5)
    assert coords.shape == (15, 2)
    torch.testing.assert_close(coords[0], torch.tensor([0.0, 0.0]), atol=0, rtol=0)
    torch.testing.assert_close(coords[4], torch.tensor([1.0, 0.0]), atol=0, rtol=0)  # x along W
    torch.testing.assert_close(coords[-1], torch.tensor([1.0, 1.0]), atol=0, rtol=0)


def test_positional_encoding_beats_raw_coordinates():
    target = high_frequency_image()
    runs = {L: fit_image(target, ImageFitConfig(num_frequencies=L, iterations=300, lr=5e-3,
                                                filter_size=64), progress=False) for L in (0, 6)}
    # raw coordinates cannot represent 6 cycles across the image in 300 steps; L = 6 can
    assert runs[6].psnr > runs[0].psnr + 6.0, {L: r.psnr for L, r in runs.items()}
    assert runs[6].curve[-1][0] == 300 and len(runs[6].curve) == 12


def test_bf16_loop_keeps_fp32_weights_and_tracks_the_fp32_loop():
    """bf16 autocast is for the matmuls only: parameters, Adam and the reported PSNR stay
    fp32, and a short fit lands close to the plain fp32 loop's."""
    target = high_frequency_image()
    runs = {p: fit_image(target, ImageFitConfig(iterations=300, lr=2e-3, filter_size=64,
                                                precision=p), progress=False)
            for p in ("fp32", "bf16")}
    assert all(t.dtype == torch.float32 for t in runs["bf16"].model.state_dict().values())
    assert runs["bf16"].reconstruction.dtype == np.float32
    psnrs = {p: r.psnr for p, r in runs.items()}
    # Adam's end point wobbles by a dB or two between runs (thread count, rounding); a
    # broken bf16 path (e.g. weights stored in bf16, or no learning) is off by far more
    assert psnrs["fp32"] > 22.0 and psnrs["bf16"] > 22.0, psnrs
    assert abs(psnrs["bf16"] - psnrs["fp32"]) < 3.0, psnrs
    # and it really ran in bf16: the two trajectories differ
    assert runs["bf16"].curve != runs["fp32"].curve


def _write_png(path, H=12, W=16):
    Image.fromarray((high_frequency_image(H, W) * 255).astype(np.uint8)).save(path)


def _cli(*args):
    """nerf-train ARGS, in-process (tests/in_process.py)."""
    return in_process.run(main, *args)


def test_cli_writes_complete_outputs(tmp_path):
    _write_png(tmp_path / "t.png")
    out = tmp_path / "run"
    proc = _cli("image", tmp_path / "t.png", "--iterations", 50, "--out", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    for name in ("reconstruction.png", "psnr.png", "comparison.png", "checkpoint.pt",
                 "metrics.json"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"psnr", "iterations", "seconds", "curve", "image", "frequencies"}
    assert metrics["iterations"] == 50 and metrics["image"] == [12, 16]
    assert metrics["frequencies"] == 6 and metrics["curve"][-1][0] == 50
    assert metrics["psnr"] > 5 and metrics["seconds"] > 0
    model = build_model(load_checkpoint(out / "checkpoint.pt"))
    assert model.config.num_frequencies == 6
    assert not list(out.glob(".*")), "temporary files left behind"


def test_cli_compare_writes_figure(tmp_path):
    _write_png(tmp_path / "t.png")
    proc = _cli("image", tmp_path / "t.png", "--iterations", 20, "--compare", "0,2",
                "--out", tmp_path / "cmp", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "cmp" / "comparison.png").is_file()
    assert (tmp_path / "cmp" / "L0" / "metrics.json").is_file()
    assert (tmp_path / "cmp" / "L2" / "metrics.json").is_file()


@pytest.mark.parametrize("setup,args,message", [
    ("none", ["missing.png"], "missing.png: no such image file"),
    ("text", ["bad.png"], "bad.png: not an image"),
    ("truncated", ["cut.png"], "cut.png"),
    ("zero", ["zero.png"], "zero.png"),
    ("good", ["good.png", "--frequencies", "-1"], "--frequencies"),
    ("good", ["good.png", "--iterations", "0"], "--iterations"),
    ("good", ["good.png", "--iterations", "-5"], "--iterations"),
])
def test_cli_bad_input(tmp_path, setup, args, message, capsys, battery):
    if setup == "text":
        (tmp_path / "bad.png").write_text("hello")
    elif setup == "truncated":
        _write_png(tmp_path / "full.png", 64, 64)
        (tmp_path / "cut.png").write_bytes((tmp_path / "full.png").read_bytes()[:120])
    elif setup == "zero":
        (tmp_path / "zero.png").write_bytes(b"")
    elif setup == "good":
        _write_png(tmp_path / "good.png")
    out = tmp_path / "out"
    argv = ["image", *[str(tmp_path / a) if a.endswith(".png") else a for a in args],
            "--out", str(out), "--iterations" if "--iterations" not in args else "--seed", "5"]
    # in-process (a subprocess per case cost ~5 s of torch import each)
    battery.refused(capsys, lambda: main(argv), message)
    assert not out.exists(), "no output on bad input"

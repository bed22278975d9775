"""train/evaluate.py: SSIM (hand-worked and against a brute-force reference), scoring views,
the outputs of `nerf-train eval`."""

from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pytest
from PIL import Image

from export.format.errors import UserError
from train import evaluate
from train.evaluate import (EvalViews, SSIM_SETTINGS, evaluate_views, file_name,
                            format_table, over_background, ssim, write_outputs)


def _reference_ssim(x: np.ndarray, y: np.ndarray) -> float:
    """Wang et al.'s SSIM written out: an 11×11 Gaussian window (σ = 1.5) over every position
    where it fits, weighted means, variances and covariance, K1 = 0.01, K2 = 0.03, L = 1; the
    mean over positions per channel, then over channels."""
    taps = np.arange(-5, 6)
    g = np.exp(-taps**2 / (2 * 1.5**2))
    window = np.outer(g, g) / np.outer(g, g).sum()
    C1, C2 = 0.01**2, 0.03**2
    H, W, C = x.shape
    scores = []
    for c in range(C):
        values = []
        for i in range(H - 10):
            for j in range(W - 10):
                px, py = x[i:i + 11, j:j + 11, c], y[i:i + 11, j:j + 11, c]
                mx, my = (window * px).sum(), (window * py).sum()
                vx = (window * (px - mx) ** 2).sum()
                vy = (window * (py - my) ** 2).sum()
                cxy = (window * (px - mx) * (py - my)).sum()
                values.append((2 * mx * my + C1) * (2 * cxy + C2)
                              / ((mx**2 + my**2 + C1) * (vx + vy + C2)))
        scores.append(np.mean(values))
    return float(np.mean(scores))


def test_ssim_of_two_flat_images_is_the_luminance_term():
    x = np.full((16, 16, 3), 0.5)
    y = np.full((16, 16, 3), 0.25)
    # σx = σy = σxy = 0, so the contrast-structure term is C2 / C2 = 1 and
    # SSIM = (2·0.5·0.25 + C1) / (0.5² + 0.25² + C1) with C1 = (0.01·1)² = 1e-4
    #      = 0.2501 / 0.3126 = 0.800063979…
    assert ssim(x, y) == pytest.approx(0.2501 / 0.3126, abs=1e-9)
    assert ssim(x, x) == pytest.approx(1.0, abs=1e-12)


def test_ssim_matches_the_written_out_formula_on_random_images():
    rng = np.random.default_rng(0)
    x = rng.random((20, 24, 3))
    y = np.clip(x + 0.2 * rng.standard_normal(x.shape), 0, 1)
    expected = _reference_ssim(x, y)
    assert ssim(x, y) == pytest.approx(expected, abs=1e-9)
    assert 0.2 < expected < 0.95  # a real, partial match
    assert SSIM_SETTINGS["sigma"] == 1.5 and SSIM_SETTINGS["data_range"] == 1.0


def test_ssim_refuses_images_smaller_than_its_window():
    with pytest.raises(ValueError, match="at least 11x11"):
        ssim(np.zeros((10, 12, 3)), np.zeros((10, 12, 3)))


def test_over_background_composites_the_raw_render():
    rgb = np.array([[[0.2, 0.1, 0.0]]], np.float32)
    opacity = np.array([[0.25]], np.float32)
    # 0.2 + 0.75·1, 0.1 + 0.75·0.5, 0 + 0.75·0
    np.testing.assert_allclose(over_background(rgb, opacity, (1.0, 0.5, 0.0)),
                               [[[0.95, 0.475, 0.0]]], atol=1e-7)


def _views(n=3, H=16, W=20, background=(1.0, 1.0, 1.0)):
    rng = np.random.default_rng(1)
    rgb = 0.5 * rng.random((n, H, W, 3)).astype(np.float32)
    opacity = np.ones((n, H, W), np.float32)
    opacity[:, :4] = 0.0  # a strip of background
    rgb[:, :4] = 0.0
    images = [over_background(c, o, background) for c, o in zip(rgb, opacity)]
    views = EvalViews(names=[f"test/r_{i}" for i in range(n)], images=images,
                      poses=np.stack([np.eye(4)] * n), intrinsics=np.stack([np.eye(3)] * n),
                      background=background)
    return views, rgb, opacity


def test_evaluate_views_scores_each_view_and_averages():
    views, rgb, opacity = _views()
    calls = []

    def perfect(pose, K, H, W):
        i = len(calls)
        calls.append((H, W))
        return rgb[i], opacity[i]

    result = evaluate_views(perfect, views, progress=False)
    assert calls == [(16, 20)] * 3
    assert result["psnr"] == math.inf and result["ssim"] == pytest.approx(1.0, abs=1e-12)

    calls.clear()

    def brighter(pose, K, H, W):  # +0.1 on the object only: MSE = 0.01 · 12/16 of the pixels
        i = len(calls)
        calls.append(i)
        return rgb[i] + 0.1 * opacity[i][..., None], opacity[i]

    result = evaluate_views(brighter, views, progress=False)
    expected = 10 * math.log10(1 / (0.01 * 12 / 16))
    assert [v["psnr"] for v in result["per_view"]] == pytest.approx([expected] * 3, abs=1e-4)
    assert result["psnr"] == pytest.approx(expected, abs=1e-4)
    assert result["ssim"] < 1.0
    assert [v["name"] for v in result["per_view"]] == ["test/r_0", "test/r_1", "test/r_2"]


def test_write_outputs_metrics_renders_and_table(tmp_path, capsys):
    views, rgb, opacity = _views(n=2)
    result = evaluate_views(lambda p, K, H, W: (rgb[0], opacity[0]), views, progress=False)
    metrics = write_outputs(result, tmp_path / "eval", model="runs/x/checkpoint.pt",
                            split="test", background=(1.0, 1.0, 1.0))
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert saved["ssim"] == metrics["ssim"] and metrics["psnr"] == math.inf  # written "inf"
    assert set(saved) == {"psnr", "ssim", "per_view", "split", "size", "background", "seconds",
                          "model"}
    assert saved["per_view"][0] == {"name": "test/r_0", "psnr": "inf", "ssim": 1.0}
    assert (saved["split"], saved["size"], saved["background"]) == ("test", 20, [1.0, 1.0, 1.0])
    assert saved["model"] == "runs/x/checkpoint.pt"
    render = np.asarray(Image.open(tmp_path / "eval" / "renders" / "test_r_1.png"))
    assert render.shape == (16, 20, 3)
    np.testing.assert_allclose(render / 255.0, views.images[0], atol=0.5 / 255 + 1e-6)
    table = capsys.readouterr().out
    assert "test/r_1" in table and "mean of 2" in table


def test_write_outputs_into_an_earlier_run_replaces_its_renders_whole_or_not_at_all(
        tmp_path, monkeypatch, capsys):
    """A re-run into the same folder that fails (a full disk at metrics.json) leaves the
    earlier renders as they were; one that succeeds leaves exactly its own renders."""
    views, rgb, opacity = _views(n=2)
    result = evaluate_views(lambda p, K, H, W: (rgb[0], opacity[0]), views, progress=False)
    out = tmp_path / "eval"
    (out / "renders").mkdir(parents=True)
    earlier = ["notes.txt", "test_r_0.png", "test_r_1.png", "test_r_7.png"]
    for name in earlier:
        (out / "renders" / name).write_bytes(b"earlier")

    def full_disk(path, data):
        raise UserError(f"{path}: cannot write (No space left on device)")

    monkeypatch.setattr(evaluate, "write_json", full_disk)
    with pytest.raises(UserError, match="metrics.json: cannot write"):
        write_outputs(result, out, model="m.onnx", split="test", background=(1.0, 1.0, 1.0))
    assert sorted(os.listdir(out)) == ["renders"]
    assert sorted(os.listdir(out / "renders")) == earlier
    assert {(out / "renders" / name).read_bytes() for name in earlier} == {b"earlier"}
    monkeypatch.undo()
    write_outputs(result, out, model="m.onnx", split="test", background=(1.0, 1.0, 1.0))
    assert sorted(os.listdir(out / "renders")) == ["notes.txt", "test_r_0.png", "test_r_1.png"]
    assert sorted(os.listdir(out)) == ["metrics.json", "renders"]


def test_file_names_and_table_format():
    assert file_name("test/r_0") == "test_r_0.png"
    assert file_name("images/frame 01") == "images_frame_01.png"
    table = format_table([{"name": "r_0", "psnr": 31.234, "ssim": 0.95678}], 31.234, 0.95678)
    assert table.splitlines()[1] == "r_0      31.23  0.9568"


# ---------------------------------------------------------------------------------------------
# `nerf-train eval` on a small model, from its checkpoint and from its ONNX export

PARITY_ATOL = 1e-4  # per pixel, rtol 0: torch vs onnxruntime + the GLSL compositor


@pytest.fixture(scope="module")
def small_model(module_scene_folders, tmp_path_factory):
    """A small random NeRF (width 32) saved with a white background and exported (a few
    seconds); the data is the procedural scene as a nerf_synthetic folder (16×16)."""
    import torch

    from export.onnx_export import export_checkpoint
    from train.checkpoint import save_checkpoint
    from train.models import NerfConfig, NerfMLP
    from train.procedural import FAR, NEAR, procedural_intrinsics, procedural_poses

    folder = tmp_path_factory.mktemp("eval-model")
    torch.manual_seed(0)
    render_config = {"near": NEAR, "far": FAR, "n_samples": 24, "height": 16, "width": 16,
                     "intrinsics": procedural_intrinsics(16).tolist(),
                     "poses": procedural_poses(4).tolist(), "scene_center": [0, 0, 0],
                     "scene_radius": 0.6, "background": [1.0, 1.0, 1.0]}
    save_checkpoint(folder / "checkpoint.pt", kind="nerf", iteration=0,
                    model=NerfMLP(NerfConfig(width=32, color_width=16)),
                    render_config=render_config)
    export_checkpoint(folder / "checkpoint.pt", folder / "model.onnx")
    return folder / "checkpoint.pt", folder / "model.onnx", module_scene_folders


def _gl_or_skip():
    from export.format.errors import UserError
    from viewer.gl import create_context

    try:
        create_context(require=430).release()
    except UserError as error:
        pytest.skip(f"no OpenGL 4.3 context: {error}")


def test_eval_from_checkpoint_and_onnx_agree(small_model, capsys):
    from train.cli import onnx_renderer
    from train.data import load_scene
    from train.evaluate import checkpoint_renderer, views_from_scene

    checkpoint, onnx, folders = small_model
    _gl_or_skip()
    views = views_from_scene(load_scene(folders.nerf_synthetic, split="test",
                                        background="white"))
    torch_render, config = checkpoint_renderer(checkpoint)
    onnx_render, metadata, close = onnx_renderer(onnx, 4096)
    try:
        from_torch = evaluate_views(torch_render, views, progress=False)
        from_onnx = evaluate_views(onnx_render, views, progress=False)
    finally:
        close()
    assert config["background"] == metadata["background"] == [1.0, 1.0, 1.0]
    for a, b in zip(from_torch["renders"], from_onnx["renders"]):
        np.testing.assert_allclose(b, a, atol=PARITY_ATOL, rtol=0)
    assert from_onnx["psnr"] == pytest.approx(from_torch["psnr"], abs=1e-3)
    assert from_onnx["ssim"] == pytest.approx(from_torch["ssim"], abs=1e-3)


def test_eval_samples_renders_checkpoint_and_onnx_alike_at_another_count(small_model):
    """`nerf-train eval --samples N`: both renderers take N samples a ray instead of the
    model's 24 (the renders change) and still agree."""
    from train.cli import onnx_renderer
    from train.data import load_scene
    from train.evaluate import checkpoint_renderer, views_from_scene

    checkpoint, onnx, folders = small_model
    _gl_or_skip()
    views = views_from_scene(load_scene(folders.nerf_synthetic, split="test",
                                        background="white"))
    default = evaluate_views(checkpoint_renderer(checkpoint)[0], views, progress=False)
    torch_render, config = checkpoint_renderer(checkpoint, samples=60)
    onnx_render, metadata, close = onnx_renderer(onnx, 4096, samples=60)
    try:
        from_torch = evaluate_views(torch_render, views, progress=False)
        from_onnx = evaluate_views(onnx_render, views, progress=False)
    finally:
        close()
    assert config["n_samples"] == 60 and metadata["n_samples"] == 24
    for a, b, before in zip(from_torch["renders"], from_onnx["renders"], default["renders"]):
        np.testing.assert_allclose(b, a, atol=PARITY_ATOL, rtol=0)
        assert np.abs(a - before).max() > 1e-3  # another sampling, another picture


def test_eval_command_writes_metrics_renders_and_table(small_model, tmp_path, capsys):
    from train.cli import main

    checkpoint, onnx, folders = small_model
    assert main(["eval", str(checkpoint), str(folders.nerf_synthetic), "--device", "cpu",
                 "--quiet", "--out", str(tmp_path / "ckpt")]) == 0
    out = capsys.readouterr().out
    assert "test/r_4" in out and "mean of 2" in out and "test: PSNR" in out
    metrics = json.loads((tmp_path / "ckpt" / "metrics.json").read_text())
    assert (metrics["split"], metrics["size"], metrics["background"]) == ("test", 16,
                                                                          [1.0, 1.0, 1.0])
    assert [v["name"] for v in metrics["per_view"]] == ["test/r_4", "test/r_5"]
    assert sorted(p.name for p in (tmp_path / "ckpt" / "renders").iterdir()) == [
        "test_r_4.png", "test_r_5.png"]
    # --size, --background, another split, and the default --out beside the model
    assert main(["eval", str(checkpoint), str(folders.nerf_synthetic), "--device", "cpu",
                 "--quiet", "--split", "train", "--size", "12", "--background", "black"]) == 0
    metrics = json.loads((checkpoint.parent / "eval_train" / "metrics.json").read_text())
    assert (metrics["split"], metrics["size"], metrics["background"]) == ("train", 12,
                                                                          [0.0, 0.0, 0.0])
    assert len(metrics["per_view"]) == 4
    _gl_or_skip()
    assert main(["eval", str(onnx), str(folders.nerf_synthetic), "--quiet",
                 "--out", str(tmp_path / "onnx")]) == 0
    from_onnx = json.loads((tmp_path / "onnx" / "metrics.json").read_text())
    from_torch = json.loads((tmp_path / "ckpt" / "metrics.json").read_text())
    assert from_onnx["psnr"] == pytest.approx(from_torch["psnr"], abs=1e-3)
    assert from_onnx["model"] == str(onnx)


@pytest.mark.parametrize("argv, problem", [
    (["--split", "val"], "no transforms_val.json (splits here: test, train)"),
    (["--size", "8"], "SSIM needs views of at least 11x11"),
    (["--background", "pink"], "invalid choice"),
])
def test_eval_bad_input_is_one_line_and_writes_nothing(small_model, tmp_path, capsys, argv,
                                                       problem):
    from train.cli import main

    checkpoint, _, folders = small_model
    code = main(["eval", str(checkpoint), str(folders.nerf_synthetic), "--device", "cpu",
                 "--quiet", "--out", str(tmp_path / "out"), *argv]) if argv[0] != \
        "--background" else None
    if code is None:  # argparse's own errors exit
        with pytest.raises(SystemExit) as caught:
            main(["eval", str(checkpoint), str(folders.nerf_synthetic), *argv])
        code = caught.value.code
    err = capsys.readouterr().err
    assert code == 2 and problem in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


def test_eval_of_a_missing_model_names_it(tmp_path, capsys):
    from train.cli import main

    assert main(["eval", str(tmp_path / "nope.pt"), "procedural"]) == 2
    assert "nope.pt: no such checkpoint file" in capsys.readouterr().err


def test_eval_loads_the_data_at_the_models_training_scale(small_model, tmp_path, monkeypatch):
    """data_from_world (model world -> data file) = scaling(3) means the run loaded its data
    with --scale 1/3: eval does the same unless --scale is given."""
    import torch

    from export.format.conventions import scaling
    from train import cli

    checkpoint, _, folders = small_model
    payload = torch.load(checkpoint, weights_only=True)
    payload["render_config"]["data_from_world"] = scaling(3.0).tolist()
    torch.save(payload, tmp_path / "scaled.pt")
    seen = []
    monkeypatch.setattr(cli, "load_scene", lambda *a, **k: seen.append(k["scale"])
                        or cli.__dict__["_real_load_scene"](*a, **k), raising=True)
    monkeypatch.setitem(cli.__dict__, "_real_load_scene", __import__(
        "train.data", fromlist=["load_scene"]).load_scene)
    for extra in ([], ["--scale", "0.5"]):
        assert cli.main(["eval", str(tmp_path / "scaled.pt"), str(folders.nerfstudio),
                         "--split", "test", "--device", "cpu", "--quiet",
                         "--out", str(tmp_path / "out"), *extra]) == 0
    assert seen == [pytest.approx(1 / 3), 0.5]
    assert cli.trained_scale({}) is None
    assert cli.trained_scale({"data_from_world": scaling(1.0).tolist()}) is None  # old files


def test_eval_scores_a_capture_at_the_downscale_the_model_trained_at(tmp_path, capsys):
    """A model trained with --downscale 2 on an LLFF folder is scored on images_2/ without
    being told (a note says so); images/ alone is resized to it; --downscale still wins."""
    from tests.train.test_llff import FULL_W, write_llff
    from train.cli import main

    root, _ = write_llff(tmp_path / "capture", n_views=10, factors=(2,), full=True)
    run = tmp_path / "run"
    assert main(["scene", str(root), "--downscale", "2", "--preset", "fast", "--iterations",
                 "1", "--samples", "8", "--out", str(run), "--quiet"]) == 0
    capsys.readouterr()

    def scored(data, *args):
        out = tmp_path / f"eval{len(list(tmp_path.glob('eval*')))}"
        assert main(["eval", str(run / "checkpoint.pt"), str(data), "--out", str(out),
                     *args]) == 0
        printed = capsys.readouterr().out
        widths = {Image.open(p).size[0] for p in (out / "renders").glob("*.png")}
        return widths, printed

    widths, printed = scored(root)
    assert widths == {FULL_W // 2} and "note: --downscale 2: images_2/ holds" in printed
    widths, printed = scored(root, "--downscale", "1")
    assert widths == {FULL_W} and "note:" not in printed
    shutil.rmtree(root / "images_2")  # images/ alone: resized twice
    widths, printed = scored(root)
    assert widths == {FULL_W // 2} and "images/ resized 2 times" in printed


def test_eval_scores_a_real_transforms_capture_at_the_width_the_model_trained_at(tmp_path,
                                                                                 capsys):
    """A real capture as a transforms.json trained with --size: `nerf-train eval` without
    --size scores its views at that width (a note says so), as the progress curve did; an
    explicit --size still wins."""
    from tests.train.test_llff import FULL_W, write_llff, write_transforms
    from train.cli import main

    root, poses = write_llff(tmp_path / "capture", n_views=10, factors=(2,))
    data = write_transforms(root, poses)  # images_2: 30 px wide
    run = tmp_path / "run"
    assert main(["scene", str(data), "--size", "16", "--preset", "fast", "--iterations", "1",
                 "--samples", "8", "--out", str(run), "--quiet"]) == 0
    capsys.readouterr()
    for extra, width in (([], 16), (["--size", str(FULL_W // 2)], FULL_W // 2)):
        out = tmp_path / f"eval{width}"
        assert main(["eval", str(run / "checkpoint.pt"), str(data), "--out", str(out),
                     *extra]) == 0
        printed = capsys.readouterr().out
        assert {Image.open(p).size[0] for p in (out / "renders").glob("*.png")} == {width}
        assert ("note: --size 16: the width the model was trained at" in printed) == (not extra)

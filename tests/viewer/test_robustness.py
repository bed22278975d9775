"""nerf-view when things go wrong (issue 15): the real window under Xvfb resized to 1×1 and to
3840×2160, minimised during a frame, closed during inference, with inference failing midway;
the X display itself captured (what a person sees); models whose metadata is broken; a bake
that finds nothing; a read-only model folder; sizes that cannot fit. The analytic models of
conftest.py stand in for trained ones."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper
from PIL import Image

REPO = Path(__file__).resolve().parents[2]


def _picture(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def _not_blank(picture: np.ndarray) -> bool:
    return picture.std() > 10 and len(np.unique(picture.reshape(-1, 3), axis=0)) > 50


def _viewer(args, display: str | None = None, code: str | None = None, env=None, **popen):
    """nerf-view in its own process (no EGL context there); `code`: Python run before
    viewer.cli.main (a fault injection)."""
    prelude = code or ""
    program = prelude + "\nimport sys\nfrom viewer.cli import main\nsys.exit(main(sys.argv[1:]))\n"
    environment = {**os.environ, **(env or {})}
    if display:
        environment["DISPLAY"] = display
    return [sys.executable, "-c", program, *map(str, args)], dict(cwd=REPO, env=environment,
                                                                  **popen)


def run_viewer(args, display=None, code=None, env=None, timeout=120):
    argv, options = _viewer(args, display, code, env)
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, **options)


def script_file(folder: Path, steps: list[dict]) -> Path:
    path = folder / "script.json"
    path.write_text(json.dumps(steps))
    return path


def assert_clean_exit(result) -> None:
    """Exit 0, nothing on stderr: no failed frame, no GL error (the window checks ctx.error
    every loop and reports it there)."""
    assert result.returncode == 0, result.stderr
    assert result.stderr == "", result.stderr


# --- the window under Xvfb -------------------------------------------------------------------

def test_resize_to_one_pixel_and_to_3840x2160(analytic_models, xvfb_4k, tmp_path):
    tiny, big, back = tmp_path / "tiny.png", tmp_path / "big.png", tmp_path / "back.png"
    script = script_file(tmp_path, [
        {"wait": "idle"}, {"resize": [1, 1]}, {"wait": "idle"}, {"screenshot": str(tiny)},
        {"resize": [3840, 2160]}, {"wait": "idle"}, {"screenshot": str(big)},
        {"resize": [160, 120]}, {"wait": "idle"}, {"screenshot": str(back)}])
    # 2 samples a ray: the window's sizes are what is tested, and a 4K frame of 32 samples
    # cost this test a minute
    result = run_viewer([analytic_models["scene"], "--script", script, "--width", 160,
                         "--height", 120, "--samples", 2], xvfb_4k)
    assert_clean_exit(result)
    assert _picture(tiny).shape == (1, 1, 3)
    assert _picture(big).shape == (2160, 3840, 3) and _not_blank(_picture(big))
    assert _picture(back).shape == (120, 160, 3) and _not_blank(_picture(back))


def test_minimised_during_a_frame_then_restored(analytic_models, xvfb, tmp_path):
    shot = tmp_path / "restored.png"
    script = script_file(tmp_path, [  # no wait first: the first frame is being rendered
        {"iconify": True}, {"sleep": 0.5}, {"restore": True}, {"wait": "idle"},
        {"screenshot": str(shot)}])
    result = run_viewer([analytic_models["scene"], "--script", script, "--width", 160,
                         "--height", 120, "--samples", 256], xvfb)
    assert_clean_exit(result)
    assert _not_blank(_picture(shot))


def test_closed_during_inference_exits_at_once(analytic_models, xvfb, tmp_path):
    script = script_file(tmp_path, [{"sleep": 0.3}, {"quit": True}])
    start = time.perf_counter()
    # 320×240 × 4096 samples: a frame of minutes on this CPU, quit 0.3 s into it
    result = run_viewer([analytic_models["scene"], "--script", script, "--width", 320,
                         "--height", 240, "--samples", 4096, "--no-bake"], xvfb)
    seconds = time.perf_counter() - start
    assert_clean_exit(result)
    # the progressive preview may finish in time; the full-size frame must not have
    assert "320×240" not in result.stdout, result.stdout
    assert seconds < 30, f"quitting waited for the frame: {seconds:.0f} s"


FAIL_WHILE_FLAGGED = """
import os
from export.format import runtime
_run = runtime.OnnxModel.run
def _failing_run(self, *args, **kwargs):  # fails between two screenshots of the script
    if os.path.exists(os.environ["FAIL_FLAG"]) and not os.path.exists(os.environ["OK_FLAG"]):
        raise RuntimeError("injected inference failure")
    return _run(self, *args, **kwargs)
runtime.OnnxModel.run = _failing_run
"""


def test_inference_failing_midway_is_shown_and_the_window_recovers(analytic_models, xvfb,
                                                                   tmp_path):
    before, during, after, reset = (tmp_path / f"{name}.png"
                                    for name in ("before", "during", "after", "reset"))
    fail, ok = tmp_path / "fail.png", tmp_path / "ok.png"  # screenshots as the switch
    script = script_file(tmp_path, [
        {"wait": "idle"}, {"screenshot": str(before)},
        {"screenshot": str(fail)},  # from here inference fails
        {"drag": [60, 60, 120, 75], "steps": 4}, {"wait": "idle"},
        {"key": "3"}, {"key": "1"}, {"screenshot": str(during)},  # still answers keys, draws
        {"screenshot": str(ok)},  # from here it works again
        {"drag": [20, 60, 150, 60], "steps": 4}, {"wait": "frame"}, {"wait": "idle"},
        {"screenshot": str(after)},
        {"key": "r"}, {"wait": "idle"}, {"screenshot": str(reset)}])
    result = run_viewer([analytic_models["scene"], "--script", script, "--width", 160,
                         "--height", 120, "--no-bake"], xvfb, FAIL_WHILE_FLAGGED,
                        {"FAIL_FLAG": str(fail), "OK_FLAG": str(ok)})
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr and "GL_" not in result.stderr, result.stderr
    assert "injected inference failure" in result.stderr  # shown, then repeated at exit
    assert "error" not in result.stdout.split("last title:")[1]  # recovered: no error shown
    assert _picture(during).shape == (120, 160, 3)
    assert _not_blank(_picture(after)) and np.abs(_picture(after) - _picture(before)).mean() > 2
    np.testing.assert_array_equal(_picture(reset), _picture(before))  # R: the first view


def test_returning_to_a_rendered_view_clears_the_error(analytic_models, xvfb, tmp_path):
    fail = tmp_path / "fail.png"
    script = script_file(tmp_path, [
        {"wait": "idle"}, {"screenshot": str(fail)},  # from here inference fails, to the end
        {"drag": [60, 60, 120, 75], "steps": 4}, {"wait": "idle"},
        {"key": "r"}, {"sleep": 0.3}])  # back to the first view, whose frame is on screen
    result = run_viewer([analytic_models["scene"], "--script", script, "--width", 160,
                         "--height", 120, "--no-bake"], xvfb, FAIL_WHILE_FLAGGED,
                        {"FAIL_FLAG": str(fail), "OK_FLAG": str(tmp_path / "never")})
    assert result.returncode == 0, result.stderr
    assert "injected inference failure" in result.stderr  # it was shown
    assert "error" not in result.stdout.split("last title:")[1], result.stdout  # and is gone


def _capture_display(display: str) -> np.ndarray:
    """The X server's root window as a person would see it (xwd | ImageMagick convert)."""
    xwd = subprocess.run(["xwd", "-root", "-silent", "-display", display], capture_output=True,
                         timeout=30, check=True)
    png = subprocess.run(["convert", "xwd:-", "png:-"], input=xwd.stdout, capture_output=True,
                         timeout=30, check=True)
    return np.asarray(Image.open(io.BytesIO(png.stdout)).convert("RGB")).astype(int)


def _lit_box(picture: np.ndarray) -> np.ndarray:
    """The picture cropped to the bounding box of its non-black pixels."""
    rows, cols = np.nonzero(picture.max(-1) > 8)
    return picture[rows.min():rows.max() + 1, cols.min():cols.max() + 1]


def test_the_x_display_shows_the_model(analytic_models, xvfb, tmp_path):
    if shutil.which("xwd") is None or shutil.which("convert") is None:
        pytest.skip("xwd (x11-apps) and convert (ImageMagick) capture the X display")
    shown = tmp_path / "shown.png"
    script = script_file(tmp_path, [{"wait": "idle"}, {"screenshot": str(shown)},
                                    {"sleep": 5.0}])
    argv, options = _viewer([analytic_models["scene"], "--script", script, "--width", 160,
                             "--height", 120], xvfb)
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               **options)
    try:
        deadline = time.monotonic() + 90
        while not shown.exists() and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.1)
        assert shown.exists(), "the window never showed its first full frame"
        time.sleep(0.5)  # the swap after the screenshot
        screen = _capture_display(xvfb)
    finally:
        out, err = process.communicate(timeout=60)
    assert process.returncode == 0 and err == "", err
    window = _picture(shown)
    assert screen.shape == (480, 640, 3)
    lit = screen.max(-1) > 8  # not a black screen: the model is on the display
    assert lit.sum() > 200 and len(np.unique(screen[lit], axis=0)) > 50
    seen, expected = _lit_box(screen), _lit_box(window)
    assert seen.shape == expected.shape  # the ball, at the size the window painted it
    assert np.abs(seen - expected).mean() < 2  # and the same pixels (8-bit, ±2 on average)


# --- models whose metadata cannot be rendered ------------------------------------------------

def with_metadata(model: Path, out: Path, **values) -> Path:
    """A copy of `model` with metadata keys replaced (JSON text given as Python values)."""
    proto = onnx.load(model)
    for entry in proto.metadata_props:
        if entry.key in values:
            entry.value = json.dumps(values[entry.key])
    onnx.save(proto, out)
    return out


BAD_METADATA = [
    ({"n_samples": 0}, "n_samples"),
    ({"near": "abc"}, "near"),
    ({"intrinsics": [[float("nan"), 0, 16], [0, 40, 16], [0, 0, 1]]}, "intrinsics"),
    ({"height": 0}, "height"),
    ({"near": 3.0}, "near"),  # beyond far
]


@pytest.mark.parametrize("values, key", BAD_METADATA, ids=[k for _, k in BAD_METADATA])
@pytest.mark.parametrize("mode", ["headless", "window"])
def test_bad_metadata_is_one_line_naming_the_key(analytic_models, xvfb, tmp_path, values, key,
                                                 mode):
    model = with_metadata(analytic_models["scene"], tmp_path / "bad.onnx", **values)
    out = tmp_path / "frame.png"
    args = [model, "--headless", "--out", out] if mode == "headless" else [model]
    result = run_viewer(args, xvfb, timeout=60)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert "bad.onnx" in result.stderr and key in result.stderr, result.stderr
    assert not out.exists()


# --- baking ----------------------------------------------------------------------------------

def faint_model(model: Path, out: Path, density: float = 2.0) -> Path:
    """The ball with a density so low that no probe reaches the bake threshold (σδ ≤ 0.025 <
    0.05), while the exact render still shows it."""
    proto = onnx.load(model)
    for tensor in proto.graph.initializer:
        if tensor.name == "density":
            tensor.CopyFrom(numpy_helper.from_array(np.array([density], np.float32), "density"))
    onnx.save(proto, out)
    return out


def test_a_bake_that_finds_nothing_falls_back_to_the_exact_render(analytic_models, tmp_path):
    model = faint_model(analytic_models["scene"], tmp_path / "faint.onnx")
    baked, exact = tmp_path / "baked.png", tmp_path / "exact.png"
    result = run_viewer([model, "--headless", "--bake", "--out", baked])
    assert result.returncode == 0, result.stderr
    if "no OpenGL 4.3" in result.stderr or "EGL" in result.stderr:
        pytest.skip(result.stderr)
    assert "rendering with every sample (exact) instead" in result.stdout, result.stdout
    assert run_viewer([model, "--headless", "--no-bake", "--out", exact]).returncode == 0
    assert _picture(baked).max() > 20  # the faint ball, not black
    np.testing.assert_array_equal(_picture(baked), _picture(exact))


def test_the_window_says_so_too(analytic_models, xvfb, tmp_path):
    model = faint_model(analytic_models["scene"], tmp_path / "faint.onnx")
    shot = tmp_path / "shown.png"
    script = script_file(tmp_path, [{"wait": "idle"}, {"screenshot": str(shot)}])
    result = run_viewer([model, "--script", script, "--width", 64], xvfb)
    assert_clean_exit(result)
    assert "rendering with every sample (exact) instead" in result.stdout, result.stdout
    assert _picture(shot).max() > 20


# --- a read-only model folder ----------------------------------------------------------------

def _read_only_run(model: Path, folder: Path, args: list, env: dict) -> subprocess.CompletedProcess:
    """nerf-view on a copy of `model` in `folder` mounted read-only (a tmpfs in a user and
    mount namespace: read-only even for root); skips where namespaces are not allowed."""
    if shutil.which("unshare") is None:
        pytest.skip("unshare (util-linux) makes the read-only mount")
    folder.mkdir(exist_ok=True)
    argv, options = _viewer([folder / model.name, *args], env=env)
    shell = (f"mount -t tmpfs tmpfs {folder} && cp {model} {folder}/ && "
             f"mount -o remount,ro {folder} && exec \"$@\"")
    result = subprocess.run(["unshare", "-Urm", "sh", "-c", shell, "sh", *argv],
                            capture_output=True, text=True, timeout=120, **options)
    if result.returncode != 0 and ("unshare" in result.stderr or "mount" in result.stderr):
        pytest.skip(f"no private read-only mount here: {result.stderr.strip()[:100]}")
    return result


@pytest.mark.parametrize("precision", ["fp32", "int8"])
def test_a_read_only_model_folder_still_bakes_and_caches(analytic_models, tmp_path, precision):
    cache = tmp_path / "cache"
    env = {"XDG_CACHE_HOME": str(cache)}
    args = ["--headless", "--bake", "--out", tmp_path / "frame.png", "--width", 12]
    if precision == "int8":
        args.append("--int8")
    for bakes in (True, False):
        result = _read_only_run(analytic_models["scene"], tmp_path / "ro", args, env)
        assert result.returncode == 0, result.stderr
        assert ("baking an occupancy grid" in result.stdout) == bakes, result.stdout
        assert (tmp_path / "frame.png").is_file()
    assert len(list((cache / "nerf-onnx").glob("*.occupancy.npz"))) == 1


# --- sizes that cannot fit -------------------------------------------------------------------

@pytest.mark.parametrize("args, fragment", [
    (["--headless", "--out", "f.png", "--width", 100000], "GiB of memory"),
    (["--headless", "--out", "f.png", "--samples", 100000000], "one ray must fit"),
    (["--headless", "--out", "f.png", "--samples", 10**8, "--block", 10**9], "GiB of memory"),
    (["--headless", "--turntable", 100000, "--out", "t.gif", "--width", 2000], "GiB of memory"),
    (["--width", 100000], "a window side is at most"),
    (["--samples", 100000000], "one ray must fit"),
])
def test_sizes_that_cannot_fit_are_refused_up_front(analytic_models, xvfb, tmp_path, args,
                                                    fragment):
    args = [tmp_path / a if str(a).endswith((".png", ".gif")) else a for a in args]
    start = time.perf_counter()
    result = run_viewer([analytic_models["scene"], *args], xvfb, timeout=60)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert fragment in result.stderr and result.stderr.count("\n") == 1, result.stderr
    assert time.perf_counter() - start < 30  # refused, not tried
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("*.gif"))


# --- outputs that cannot be written, refused before the render --------------------------------

@pytest.mark.parametrize("make, args", [
    ("folder", ["--headless", "--out", "{out}.png"]),
    ("folder", ["--headless", "--poses", "{poses}", "--out", "{out}.npz"]),
    ("folder", ["--headless", "--turntable", 3, "--out", "{out}.gif"]),
    ("missing", ["--headless", "--turntable", 3, "--out", "{out}/x.MP4"]),
])
def test_unwritable_outputs_fail_before_rendering(analytic_models, tmp_path, make, args):
    out = tmp_path / "target"
    poses = tmp_path / "poses.npz"
    np.savez(poses, poses=np.eye(4, dtype=np.float32)[None])
    args = [str(a).format(out=out, poses=poses) for a in args]
    target = Path(next(a for a in args if a.startswith(str(out))))
    if make == "folder":
        target.mkdir()
    # the injected render fails the test if it is reached: the error must come first
    code = ("from viewer import headless\n"
            "headless.HeadlessRenderer = lambda *a, **k: (_ for _ in ()).throw("
            "AssertionError('rendered before the output was checked'))\n")
    result = run_viewer([analytic_models["scene"], *args], code=code, timeout=60)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert ("is a folder" if make == "folder" else "does not exist") in result.stderr


def test_with_metadata_helper_writes_json(analytic_models, tmp_path):
    out = with_metadata(analytic_models["scene"], tmp_path / "m.onnx", n_samples=7)
    props = {p.key: p.value for p in onnx.load(out).metadata_props}
    assert json.loads(props["n_samples"]) == 7


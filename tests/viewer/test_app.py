"""The window: its pure parts (event mapping, progressive resolution, the render worker, scripts,
image pan/zoom) without a display, and a real glfw window under Xvfb driven by a script.

The models here are tiny analytic ONNX graphs written with onnx.helper (a ball of density, an
image of two ramps): the window's behaviour is under test, not the exporter, and they cost
milliseconds instead of an export's seconds."""

from __future__ import annotations

import ctypes
import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from PIL import Image

from export.files import UserError
from export.onnx_export import build_metadata
from export.runtime import open_model
from train.procedural import procedural_intrinsics, procedural_poses
from viewer.app import (AppOptions, Controls, Done, Failed, ImageTarget, Job, Progressive,
                        RenderWorker, SceneTarget, load_script, one_line, run_app)
from viewer.camera import OrbitCamera
from viewer.image_view import ImageViewState

REPO = Path(__file__).resolve().parents[2]
SIZE = 32


# --- analytic models ---------------------------------------------------------------------------

def _save(graph, metadata: dict, path: Path) -> Path:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, path)
    return path


def _tensor(name, array):
    return numpy_helper.from_array(np.asarray(array), name)


def ball_model(path: Path, broken: bool = False) -> Path:
    """points, directions -> rgb = sigmoid(p·A + d·B), sigma = 20·(0.3 − |p − c|): an off-centre
    ball whose colour varies over space, so turning the camera changes the picture.
    broken: sigma is reshaped to [7, 1], so onnxruntime fails at run time for any other n (a
    stand-in for a real inference failure such as running out of memory)."""
    nodes = [
        helper.make_node("Sub", ["points", "centre"], ["offset"]),
        helper.make_node("Mul", ["offset", "offset"], ["squares"]),
        helper.make_node("ReduceSum", ["squares", "axes"], ["distance2"], keepdims=1),
        helper.make_node("Sqrt", ["distance2"], ["distance"]),
        helper.make_node("Sub", ["radius", "distance"], ["depth_inside"]),
        helper.make_node("Mul", ["depth_inside", "density"], ["sigma_raw" if broken else "sigma"]),
        helper.make_node("MatMul", ["points", "A"], ["from_points"]),
        helper.make_node("MatMul", ["directions", "B"], ["from_dirs"]),
        helper.make_node("Add", ["from_points", "from_dirs"], ["logits"]),
        helper.make_node("Sigmoid", ["logits"], ["rgb"]),
    ]
    initialisers = [
        _tensor("centre", np.array([0.2, -0.15, 0.0], np.float32)),
        _tensor("axes", np.array([1], np.int64)),
        _tensor("radius", np.array([0.3], np.float32)),
        _tensor("density", np.array([20.0], np.float32)),
        _tensor("A", np.array([[4, -2, 1], [-1, 4, -3], [2, 1, 4]], np.float32)),
        _tensor("B", np.array([[0.3, 0, 0], [0, 0.3, 0], [0, 0, 0.3]], np.float32)),
    ]
    if broken:
        nodes.append(helper.make_node("Reshape", ["sigma_raw", "seven_rows"], ["sigma"]))
        initialisers.append(_tensor("seven_rows", np.array([7, 1], np.int64)))
    rows = ["n", 3]
    graph = helper.make_graph(
        nodes, "ball",
        [helper.make_tensor_value_info("points", TensorProto.FLOAT, rows),
         helper.make_tensor_value_info("directions", TensorProto.FLOAT, rows)],
        [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, rows),
         helper.make_tensor_value_info("sigma", TensorProto.FLOAT, ["n", 1])],
        initialisers)
    render_config = {"near": 0.667, "far": 2.0, "n_samples": 32, "height": SIZE, "width": SIZE,
                     "intrinsics": procedural_intrinsics(SIZE).tolist(),
                     "poses": procedural_poses(4).tolist(), "scene_center": [0.0, 0.0, 0.0],
                     "background": [0.0, 0.0, 0.0]}
    metadata = build_metadata("nerf", {"pos_frequencies": 0, "dir_frequencies": 0},
                              render_config, {}, opset=17)
    return _save(graph, metadata, path)


def ramp_image_model(path: Path) -> Path:
    """coords -> rgb = sigmoid(coords·A − 1): red grows along x, green along y."""
    nodes = [helper.make_node("MatMul", ["coords", "A"], ["mixed"]),
             helper.make_node("Sub", ["mixed", "one"], ["logits"]),
             helper.make_node("Sigmoid", ["logits"], ["rgb"])]
    graph = helper.make_graph(
        nodes, "ramps", [helper.make_tensor_value_info("coords", TensorProto.FLOAT, ["n", 2])],
        [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, ["n", 3])],
        [_tensor("A", np.array([[5, 0, 1], [0, 5, 1]], np.float32)),
         _tensor("one", np.array([1.0], np.float32))])
    metadata = build_metadata("image", {"num_frequencies": 0}, {"image_size": [24, 32]}, {},
                              opset=17)
    return _save(graph, metadata, path)


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("window-models")
    return {"scene": ball_model(folder / "ball.onnx"),
            "broken": ball_model(folder / "broken.onnx", broken=True),
            "image": ramp_image_model(folder / "ramps.onnx")}


def _die_with_parent() -> None:
    """In the child before exec (Linux): SIGTERM when pytest dies, so that a killed or crashed
    test run never leaves its X server behind (the fixture's teardown would not run)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


@pytest.fixture(scope="module")
def xvfb():
    """A private X server on a free display (Xvfb picks it: -displayfd); skips with the reason
    where none can be started."""
    executable = shutil.which("Xvfb")
    if executable is None:
        pytest.skip("Xvfb is not installed, so no X server can be started for a real window")
    read_end, write_end = os.pipe()
    server = subprocess.Popen([executable, "-displayfd", str(write_end), "-screen", "0",
                               "640x480x24", "-nolisten", "tcp"], pass_fds=(write_end,),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              preexec_fn=_die_with_parent)
    os.close(write_end)
    # read up to the newline before closing: Xvfb writes the number and the newline separately
    # and exits ("cannot write display number") if the pipe is gone in between
    text, deadline = b"", time.monotonic() + 15.0
    while not text.endswith(b"\n") and time.monotonic() < deadline:
        ready, _, _ = select.select([read_end], [], [], max(0.0, deadline - time.monotonic()))
        chunk = os.read(read_end, 32) if ready else b""
        if not chunk:
            break
        text += chunk
    os.close(read_end)
    number = text.decode().strip()
    if not number.isdigit():
        server.kill()
        server.wait()
        pytest.skip("Xvfb did not start within 15 s")
    yield f":{number}"
    server.terminate()
    try:
        server.wait(timeout=10)
    except subprocess.TimeoutExpired:
        server.kill()
        server.wait()


# --- pure parts --------------------------------------------------------------------------------

class Recorder:
    """A target that records what the controls asked for."""

    is_image = False

    def __init__(self):
        self.calls = []

    def rotate(self, dx, dy):
        self.calls.append(("rotate", dx, dy))

    def pan(self, dx, dy):
        self.calls.append(("pan", dx, dy))

    def zoom(self, steps, x, y):
        self.calls.append(("zoom", steps, x, y))

    def reset(self):
        self.calls.append(("reset",))


def drag(controls, button, shift, path):
    (x, y), *rest = path
    controls.cursor(x, y)
    controls.mouse_button(button, True, shift, x, y)
    for x, y in rest:
        controls.cursor(x, y)
    controls.mouse_button(button, False, shift, x, y)


def test_controls_map_drags_scroll_and_keys():
    target = Recorder()
    controls = Controls(target)
    controls.cursor(5, 5)  # moving without a button does nothing
    drag(controls, "left", False, [(10, 10), (14, 7), (20, 7)])
    drag(controls, "left", True, [(0, 0), (3, 4)])  # shift + left pans
    drag(controls, "right", False, [(0, 0), (-2, 1)])
    drag(controls, "middle", False, [(0, 0), (9, 9)])  # unmapped
    controls.scroll(2, 30, 40)
    assert target.calls == [("rotate", 4, -3), ("rotate", 6, 0), ("pan", 3, 4), ("pan", -2, 1),
                            ("zoom", 2, 30, 40)]
    assert controls.key("R") is None and target.calls[-1] == ("reset",)
    assert [controls.key(k) for k in ("1", "2", "3", "+", "-", "s", "escape", "q", "x")] == [
        "mode rgb", "mode depth", "mode opacity", "finer", "coarser", "screenshot", "quit",
        "quit", None]
    assert not controls.dragging


def test_controls_drive_the_orbit_camera_and_the_image_view():
    camera = OrbitCamera(radius=2.0, azimuth=10.0, elevation=20.0)
    controls = Controls(SceneTarget(camera))
    drag(controls, "left", False, [(0, 0), (40, -20)])  # 0.25°/pixel
    assert (camera.azimuth, camera.elevation) == pytest.approx((0.0, 15.0))
    controls.scroll(1, 0, 0)
    assert camera.radius == pytest.approx(2.0 / 1.1)
    view = ImageViewState((24, 32), (32, 24))
    image = Controls(ImageTarget(view))
    assert image.key("2") is None  # no depth view for an image
    before = view.window_to_image(10, 10)
    drag(image, "left", False, [(0, 0), (4, 2)])
    np.testing.assert_allclose(view.window_to_image(14, 12), before)  # the image follows


def test_image_view_fits_zooms_about_the_cursor_and_resets():
    view = ImageViewState((24, 32), (32, 24))  # window the size of the image: the fitted grid
    coords, inside = view.coords(32, 24)
    np.testing.assert_allclose(coords[[0, 31, -1]], [[0, 0], [1, 0], [1, 1]], atol=1e-6)
    assert inside.all()
    anchor = view.window_to_image(5, 7)
    view.zoom_at(3, 5, 7)
    assert view.zoom == pytest.approx(1.1 ** 3)
    np.testing.assert_allclose(view.window_to_image(5, 7), anchor)
    view.pan(1000, 0)
    assert not view.coords(32, 24)[1].any()  # panned off the image: nothing to evaluate
    view.reset()
    np.testing.assert_allclose(view.coords(16, 12)[0][0], [1 / 62, 1 / 46], rtol=1e-5)


def test_progressive_sizes_follow_scale_and_throughput():
    policy = Progressive(scale=0.5)
    assert policy.full_size((200, 100)) == (100, 50)
    assert policy.interactive_size((200, 100)) == (25, 12)  # no measurement yet: ¼ per side
    policy.measured(pixels=5000, seconds=1.0)  # 5000 px/s · 0.08 s = 400 px = 4² · 25
    assert policy.interactive_size((200, 100)) == (28, 14)
    policy.measured(pixels=10**9, seconds=1.0)
    assert policy.interactive_size((200, 100)) == (100, 50)  # fast enough: full while moving
    policy.finer(), policy.finer(), policy.finer()
    assert policy.scale == 1.0
    for _ in range(20):
        policy.coarser()
    assert policy.full_size((200, 100)) == (6, 3)  # 1/32 at the least


def _job(produce, refine=False):
    return Job(key=("k",), size=(2, 1), refine=refine, produce=produce)


def _results(worker, n):
    return [worker.results.get(timeout=10) for _ in range(n)]


def test_worker_streams_blocks_reports_errors_and_keeps_going():
    worker = RenderWorker()
    worker.start()
    try:
        ok = worker.submit(_job(lambda cancelled: iter(["block 0", "block 1"])))
        assert _results(worker, 3) == [(ok, "block 0"), (ok, "block 1"), (ok, Done())]

        def broken(cancelled):
            yield "block 0"
            raise RuntimeError("onnxruntime exploded\nsecond line")

        bad = worker.submit(_job(broken))
        (_, first), (job, failure) = _results(worker, 2)
        assert first == "block 0" and job is bad and isinstance(failure, Failed)
        assert failure.message == "RuntimeError: onnxruntime exploded second line"
        assert one_line(ValueError("x" * 500)) == f"ValueError: {'x' * 66} … {'x' * 134}"
        again = worker.submit(_job(lambda cancelled: iter(["fine"])))  # the worker survived
        assert _results(worker, 2) == [(again, "fine"), (again, Done())]
    finally:
        worker.stop()
    assert not worker.is_alive()


def test_worker_abandons_a_cancelled_job_between_blocks():
    gate = threading.Event()
    worker = RenderWorker()
    worker.start()
    try:
        def slow(cancelled):
            yield "block 0"
            gate.wait(10)
            yield "block 1"
            yield "block 2"

        job = worker.submit(_job(slow, refine=True))
        assert worker.results.get(timeout=10) == (job, "block 0")
        job.cancel.set()
        gate.set()
        follow = worker.submit(_job(lambda cancelled: iter([])))
        assert worker.results.get(timeout=10) == (follow, Done())  # nothing more of `job`
    finally:
        worker.stop()


def test_load_script_rejects_bad_files(tmp_path):
    path = tmp_path / "script.json"
    path.write_text('[{"key": "r"}, {"wait": "idle"}]')
    assert load_script(path) == [{"key": "r"}, {"wait": "idle"}]
    for text, fragment in (("{", "not JSON"), ('{"key": "r"}', "JSON list"),
                           ('[{"jump": 1}]', "unknown kind 'jump'")):
        path.write_text(text)
        with pytest.raises(UserError, match=fragment):
            load_script(path)
    with pytest.raises(UserError, match="cannot read"):
        load_script(tmp_path / "missing.json")


# --- the real window ---------------------------------------------------------------------------

def _picture(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def window(model: Path, display: str, folder: Path, script: list[dict], *options: str):
    """nerf-view in window mode, in its own process (no EGL context there), driven by `script`."""
    script_path = folder / "script.json"
    script_path.write_text(json.dumps(script))
    return subprocess.run([sys.executable, "-m", "viewer", str(model), "--script",
                           str(script_path), *options], capture_output=True, text=True,
                          cwd=REPO, env={**os.environ, "DISPLAY": display}, timeout=120)


def test_window_renders_drags_and_screenshots_under_xvfb(models, xvfb, tmp_path):
    shots = {name: tmp_path / f"{name}.png" for name in ("first", "turned", "reset", "opacity",
                                                          "resized", "restored")}
    script = [
        {"wait": "idle"}, {"screenshot": str(shots["first"])},
        {"drag": [60, 60, 120, 75], "steps": 6}, {"wait": "idle"},
        {"screenshot": str(shots["turned"])},
        {"key": "r"}, {"wait": "idle"}, {"screenshot": str(shots["reset"])},
        {"key": "3"}, {"screenshot": str(shots["opacity"])}, {"key": "1"},
        {"drag": [80, 60, 70, 50], "button": "right"}, {"scroll": 2}, {"key": "+"},
        {"resize": [200, 130]}, {"wait": "idle"}, {"screenshot": str(shots["resized"])},
        {"iconify": True}, {"sleep": 0.2}, {"restore": True}, {"wait": "idle"},
        {"screenshot": str(shots["restored"])},
    ]
    result = window(models["scene"], xvfb, tmp_path, script, "--width", "160", "--height", "120")
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""  # no GL error (ctx.error is checked every loop) nor failed frame
    frames = int(re.search(r"(\d+) frames rendered", result.stdout).group(1))
    assert frames >= 5, result.stdout
    first, turned = _picture(shots["first"]), _picture(shots["turned"])
    assert first.shape == (120, 160, 3)
    assert first.std() > 10 and len(np.unique(first.reshape(-1, 3), axis=0)) > 50  # not blank
    assert np.abs(first - turned).mean() > 2  # the drag turned the camera
    np.testing.assert_array_equal(_picture(shots["reset"]), first)  # R: back to the first pose
    opacity = _picture(shots["opacity"])
    assert (opacity[..., 0] == opacity[..., 1]).all() and np.abs(opacity - first).mean() > 2
    assert _picture(shots["resized"]).shape == (130, 200, 3)
    assert _picture(shots["restored"]).std() > 10


def test_image_model_window_pans_under_xvfb(models, xvfb, tmp_path):
    first, panned = tmp_path / "first.png", tmp_path / "panned.png"
    result = window(models["image"], xvfb, tmp_path, [
        {"wait": "idle"}, {"screenshot": str(first)},
        {"drag": [10, 10, 30, 20]}, {"scroll": 1, "at": [5, 5]}, {"wait": "idle"},
        {"screenshot": str(panned)}], "--width", "64", "--height", "48", "--int8")
    assert result.returncode == 0 and result.stderr == "", result.stderr
    assert int(re.search(r"(\d+) frames rendered", result.stdout).group(1)) >= 2
    assert "64×48" in result.stdout and "1 spp" in result.stdout  # the title at exit
    assert " · int8 · " in result.stdout  # an approximate mode says so in the title
    a, b = _picture(first), _picture(panned)
    assert a.shape == (48, 64, 3) and np.abs(a - b).mean() > 2
    assert a[..., 0][:, -1].mean() > a[..., 0][:, 0].mean()  # red grows to the right


def test_an_inference_error_is_shown_not_a_crash(models, xvfb, tmp_path):
    result = window(models["broken"], xvfb, tmp_path,
                    [{"wait": "idle"}, {"key": "2"}, {"sleep": 0.1}], "--width", "64")
    assert result.returncode == 0, result.stderr
    assert "0 frames rendered" in result.stdout
    assert "error: " in result.stdout.split("last title:")[1]  # shown in the title
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert "1 error(s) shown" in result.stderr
    assert "cannot be reshaped to the requested shape" in result.stderr  # the useful end survives


def test_the_window_refuses_a_thread_with_an_egl_context_current(models, gl_ctx):
    # in this process the session's headless EGL context is current: GLX would make Xlib exit
    with pytest.raises(UserError, match="EGL"):
        run_app(open_model(models["scene"]), AppOptions(width=32, height=32))


def test_window_mode_without_a_display_is_one_line(models):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run([sys.executable, "-m", "viewer", str(models["scene"])],
                            capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert "--headless" in result.stderr and "Xvfb" in result.stderr

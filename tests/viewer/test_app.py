"""The window (viewer.app): a real glfw window under Xvfb driven by a script, on the analytic
models of conftest.py. Its GL-free parts have their own files: test_controls, test_progressive,
test_worker, test_script, test_image_view."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from export.format.conventions import intrinsics_from_vertical_fov, vertical_fov
from export.format.errors import UserError
from export.format.runtime import open_model
from viewer.app import AppOptions, run_app
from viewer.path_formats import path_cameras, read_path_file
from viewer.pipeline import orbit_camera

REPO = Path(__file__).resolve().parents[2]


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


def test_window_renders_drags_and_screenshots_under_xvfb(analytic_models, xvfb, tmp_path):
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
    result = window(analytic_models["scene"], xvfb, tmp_path, script, "--width", "160",
                    "--height", "120")
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""  # no GL error (ctx.error is checked every loop) nor failed frame
    # the title at exit: the full size follows the (resized) window, at the scale +/- choose
    assert "200×130" in result.stdout and "scale 100% (+/-)" in result.stdout, result.stdout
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


def test_image_model_window_pans_under_xvfb(analytic_models, xvfb, tmp_path):
    first, panned = tmp_path / "first.png", tmp_path / "panned.png"
    result = window(analytic_models["image"], xvfb, tmp_path, [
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


def test_keys_add_keyframes_play_and_write_a_camera_path(analytic_models, xvfb, tmp_path):
    # K at the start view and after a turn, P plays (idle waits for the end), W writes
    script = [{"wait": "idle"}, {"key": "k"}, {"drag": [60, 60, 120, 75], "steps": 4},
              {"wait": "idle"}, {"key": "k"}, {"key": "p"}, {"wait": "frame"},
              {"wait": "idle"}, {"key": "w"}, {"sleep": 0.05}]
    result = window(analytic_models["scene"], xvfb, tmp_path, script, "--width", "80",
                    "--height", "60", "--screenshot-dir", str(tmp_path))
    assert result.returncode == 0 and result.stderr == "", result.stderr
    (written,) = tmp_path.glob("camera_path-*.json")
    assert f"camera path -> {written}" in result.stdout
    assert "path: 2 keyframes (path -> camera_path-" in result.stdout  # the title at exit
    model = open_model(analytic_models["scene"])
    path = path_cameras(read_path_file(written), model.metadata)
    assert len(path) == 24 and path.hw == (60, 80)  # one second from keyframe to keyframe
    start = orbit_camera(model.metadata).pose()  # the window's first view is the first keyframe
    np.testing.assert_allclose(path.poses[0], start, atol=1e-6, rtol=0)
    fov = vertical_fov(model.metadata["intrinsics"], int(model.metadata["height"]))
    np.testing.assert_allclose(path.intrinsics[0], intrinsics_from_vertical_fov(fov, 80, 60),
                               atol=1e-6, rtol=0)  # the window's view of the training camera
    assert np.abs(path.poses[-1] - start).max() > 0.1  # the turn


PLAYBACK = r"""
import json, sys, time
from export.format.runtime import open_model
from viewer import app as viewer_app

app = viewer_app.App(open_model(sys.argv[1]), viewer_app.AppOptions(width=96, height=72))
playing = lambda: app.path.title().startswith("path: playing")
drawn, waits = [], []
finish, wait = app._finish, viewer_app.glfw.wait_events_timeout


def finished(job):  # the camera-path frame (scene_target's state) of every picture shown
    if playing():
        drawn.append(job.key[0][-1])
    finish(job)


def waited(seconds):
    if playing():
        waits.append(seconds)
    wait(seconds)


app._finish, viewer_app.glfw.wait_events_timeout = finished, waited
try:
    app.command("path add")
    app.camera.azimuth += 40.0
    app.command("path add")
    app.command("path play")
    start = time.perf_counter()
    while playing() and time.perf_counter() - start < 60:
        app._iterate()
    seconds = time.perf_counter() - start
    print(json.dumps({"drawn": drawn, "waits": waits, "seconds": seconds,
                      "title": app.path.title()}), flush=True)
    app.window_size = (96, 0)  # minimised: no size for K or W
    app.command("path write")
    app.command("path add")
    print(json.dumps({"title": app.path.title(), "keyframes": len(app.path.poses)}), flush=True)
finally:
    app.close()
"""


def test_a_playing_path_shows_every_frame_once_in_order_at_its_fps(analytic_models, xvfb,
                                                                   tmp_path):
    # no --script (which polls every 10 ms): the loop's own waits set the pace
    result = subprocess.run([sys.executable, "-c", PLAYBACK, str(analytic_models["scene"])],
                            capture_output=True, text=True, cwd=REPO, timeout=120,
                            env={**os.environ, "DISPLAY": xvfb})
    assert result.returncode == 0, result.stderr
    played, minimised = (json.loads(line) for line in result.stdout.splitlines()[-2:])
    assert played["title"] == "path: 2 keyframes (path played)", played
    # every frame once, in order: no reduced picture first, no frame skipped
    assert played["drawn"] == list(range(24)), played["drawn"]
    # while playing the loop sleeps only until the next frame is due (not its idle 0.1 s) ...
    assert max(played["waits"]) <= 1 / 24 + 1e-9, played["waits"]
    assert played["seconds"] >= 23 / 24  # ... and never plays faster than 24 fps
    # W and K in a window with no size (minimised) say so instead of failing
    assert minimised["keyframes"] == 2 and "no size" in minimised["title"], minimised


LATENCY = """
import json, sys
from bench.bench_window import moves_of, script
from export.format.runtime import open_model
from viewer.app import AppOptions, run_app
from viewer.pipeline import RenderSettings
width, height, steps, interrupt, samples = (int(v) for v in sys.argv[2:])
options = AppOptions(width=width, height=height,
                     render=RenderSettings.for_window(samples=samples or None))
stats = run_app(open_model(sys.argv[1]), options,
                script(width, height, moves=3, steps=steps, interrupt=bool(interrupt)))
moves = moves_of(stats)
print(json.dumps({"first": [m.first for m in moves], "refined": [m.refined for m in moves],
                  "interrupting": [m.interrupting for m in moves], "moves": stats.moves,
                  "timeline": [frame.__dict__ for frame in stats.timeline]}))
"""


def _latency_run(model, display, *args) -> dict:
    result = subprocess.run([sys.executable, "-c", LATENCY, str(model), *map(str, args)],
                            capture_output=True, text=True, cwd=REPO, timeout=120,
                            env={**os.environ, "DISPLAY": display})
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.splitlines()[-1])


def test_the_window_shows_frames_during_a_drag_and_reports_when(analytic_models, xvfb):
    # what bench/bench_window.py measures the window's latency from; this model's moving frame
    # is the full size (~30 ms), which once made every cursor step cancel the frame under way
    seen = _latency_run(analytic_models["scene"], xvfb, 96, 72, 30, 0, 0)
    moves, timeline = seen["moves"], seen["timeline"]
    assert len(moves) == 4, seen  # the opening view and the script's three drags (~0.3 s each)
    assert len(seen["first"]) == len(seen["refined"]) == 3, seen
    for start, end in zip(moves[1:], moves[2:] + [float("inf")]):
        frames = [f for f in timeline if start <= f["view_at"] < end]
        last_change = max(f["view_at"] for f in frames)
        # pictures while the camera moved, not only once it stopped
        assert sum(f["shown_at"] < last_change for f in frames) >= 2, (start, frames)
        # the move ends on its last view, at the full size
        assert frames[-1]["full"] and frames[-1]["view_at"] == last_change, frames
        assert tuple(frames[-1]["size"]) == (96, 72)
        # while it moved, at 16 of the model's 32 samples a ray; the still view with all 32,
        # though its moving frames were the full size already
        assert all(f["samples"] == 16 for f in frames[:-1]) and frames[-1]["samples"] == 32
    assert all(first > 0 for first in seen["first"]) and all(r > 0 for r in seen["refined"])
    assert seen["interrupting"] == [False] * 3, seen  # each drag waited for its refined frame


def test_a_view_is_rendered_reduced_once_even_when_a_drag_interrupts_its_refinement(
        analytic_models, xvfb):
    # a window large enough for reduced moving frames, drags starting while the refinement
    # runs: pressing the button once cancelled it for a reduced frame of the same view, and a
    # moving frame's size, which follows the measured speed, re-rendered a view a pixel larger
    seen = _latency_run(analytic_models["scene"], xvfb, 400, 300, 8, 1, 1024)  # slow refine
    timeline = seen["timeline"]
    reduced = [f["view_at"] for f in timeline if tuple(f["size"]) != (400, 300)]
    assert len(reduced) >= 3, timeline
    assert len(set(reduced)) == len(reduced), timeline  # no view twice at reduced sizes
    assert seen["interrupting"][1:] == [True, True], seen  # the drags did interrupt


CLICK = """
import json, sys
from export.format.runtime import open_model
from viewer.app import AppOptions, run_app
from viewer.pipeline import RenderSettings
options = AppOptions(width=400, height=300, render=RenderSettings.for_window(samples=1024))
stats = run_app(open_model(sys.argv[1]), options, [
    {"wait": "idle"}, {"drag": [200, 150, 240, 160]}, {"sleep": 0.3},  # its refinement starts
    {"drag": [240, 160, 240, 160], "steps": 1}, {"wait": "idle"}])  # a click: no move
print(json.dumps({"cancelled": stats.cancelled, "timeline": [f.__dict__ for f in stats.timeline]}))
"""


def test_a_click_that_moves_nothing_leaves_the_refinement_running(analytic_models, xvfb):
    result = subprocess.run([sys.executable, "-c", CLICK, str(analytic_models["scene"])],
                            capture_output=True, text=True, cwd=REPO, timeout=120,
                            env={**os.environ, "DISPLAY": xvfb})
    assert result.returncode == 0, result.stderr
    seen = json.loads(result.stdout.splitlines()[-1])
    assert seen["timeline"][-1]["full"], seen  # the refinement finished ...
    assert seen["cancelled"] == 0, seen  # ... without being cancelled and started again


def test_an_inference_error_is_shown_not_a_crash(analytic_models, xvfb, tmp_path):
    result = window(analytic_models["broken"], xvfb, tmp_path,
                    [{"wait": "idle"}, {"key": "2"}, {"sleep": 0.1}], "--width", "64")
    assert result.returncode == 0, result.stderr
    assert "0 frames rendered" in result.stdout
    assert "error: " in result.stdout.split("last title:")[1]  # shown in the title
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert "1 error(s) shown" in result.stderr
    assert "cannot be reshaped to the requested shape" in result.stderr  # the useful end survives


def test_the_window_refuses_a_thread_with_an_egl_context_current(analytic_models, gl_ctx):
    # in this process the session's headless EGL context is current: GLX would make Xlib exit
    with pytest.raises(UserError, match="EGL"):
        run_app(open_model(analytic_models["scene"]), AppOptions(width=32, height=32))


def test_window_mode_without_a_display_is_one_line(analytic_models):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run([sys.executable, "-m", "viewer", str(analytic_models["scene"])],
                            capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr, result.stderr
    assert "--headless" in result.stderr and "Xvfb" in result.stderr

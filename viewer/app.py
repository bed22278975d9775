"""The glfw window: an orbit camera (scene models) or pan/zoom (image models), live.

Threads: the UI thread owns glfw and the GL context (GL contexts are bound to one thread): it
maps input to the camera, uploads/composites finished blocks and draws. A `RenderWorker` thread
runs the CPU half of the pipeline (rays + onnxruntime) for one requested camera state at a time.
Progressive: while the view changes, frames are requested at a reduced resolution chosen from
the measured throughput; once it has been still for SETTLE_SECONDS the full resolution follows
(cancelled between blocks if the view moves again). The last complete frame stays on screen
until the next one is done.

Pure parts (unit-tested without a window): `Controls` (events -> camera / actions),
`Progressive` (which resolution to ask for), `RenderWorker` (jobs in, blocks out).
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from export.files import UserError, atomic_path
from viewer.pipeline import DEFAULT_BLOCK_SAMPLES, DEFAULT_CHUNK, StageTimes

SETTLE_SECONDS = 0.15
"""Stillness after which the full resolution is rendered."""
INTERACTIVE_SECONDS = 0.08
"""Frame-time budget while the view moves."""
SCALE_STEP = math.sqrt(2.0)
"""+/- change the render's pixel count by 2×."""
MIN_SCALE = 1.0 / 32.0
IMAGE_BACKGROUND = (0.12, 0.12, 0.12)
MODES = ("rgb", "depth", "opacity")
SCRIPT_STEP_TIMEOUT = 120.0


# --- what the window looks at ----------------------------------------------------------------

class SceneTarget:
    """Input -> OrbitCamera. Left-drag rotates, right/shift-drag pans, scroll zooms."""

    is_image = False

    def __init__(self, camera):
        self.camera = camera

    def rotate(self, dx: float, dy: float) -> None:
        self.camera.rotate(dx, dy)

    def pan(self, dx: float, dy: float) -> None:
        self.camera.pan(dx, dy)

    def zoom(self, steps: float, x: float, y: float) -> None:
        self.camera.zoom(steps)

    def reset(self) -> None:
        self.camera.reset()

    def state(self) -> tuple:
        return tuple(np.round(self.camera.pose(), 12).ravel().tolist())


class ImageTarget:
    """Input -> ImageViewState: any drag pans, scroll zooms about the cursor."""

    is_image = True

    def __init__(self, view):
        self.view = view

    def rotate(self, dx: float, dy: float) -> None:
        self.view.pan(dx, dy)

    def pan(self, dx: float, dy: float) -> None:
        self.view.pan(dx, dy)

    def zoom(self, steps: float, x: float, y: float) -> None:
        self.view.zoom_at(steps, x, y)

    def reset(self) -> None:
        self.view.reset()

    def state(self) -> tuple:
        return self.view.state()


class Controls:
    """Maps window events (already translated from glfw codes) to the target and to commands.

    Coordinates are framebuffer pixels, y down. `key` returns a command for the app
    ("quit", "screenshot", "finer", "coarser", "mode rgb|depth|opacity") or None.
    """

    KEYS = {"escape": "quit", "q": "quit", "s": "screenshot", "+": "finer", "-": "coarser",
            "1": "mode rgb", "2": "mode depth", "3": "mode opacity"}

    def __init__(self, target):
        self.target = target
        self._drag: str | None = None  # "rotate" | "pan"
        self._last: tuple[float, float] | None = None

    def mouse_button(self, button: str, pressed: bool, shift: bool, x: float, y: float) -> None:
        if pressed and self._drag is None and button in ("left", "right"):
            self._drag = "pan" if (button == "right" or shift) else "rotate"
            self._last = (x, y)
        elif not pressed:
            self._drag = None

    def cursor(self, x: float, y: float) -> None:
        if self._drag is not None and self._last is not None:
            dx, dy = x - self._last[0], y - self._last[1]
            if dx or dy:
                (self.target.rotate if self._drag == "rotate" else self.target.pan)(dx, dy)
        self._last = (x, y)

    def scroll(self, steps: float, x: float, y: float) -> None:
        if steps:
            self.target.zoom(steps, x, y)

    def key(self, name: str) -> str | None:
        name = name.lower()
        if name == "r":
            self.target.reset()
            return None
        command = self.KEYS.get(name)
        if command and command.startswith("mode") and self.target.is_image:
            return None  # an image has no depth or opacity
        return command

    @property
    def dragging(self) -> bool:
        return self._drag is not None


class Progressive:
    """Which resolution to render: the full one (window × scale) when still, a reduced one
    sized to INTERACTIVE_SECONDS from the measured pixels per second while moving."""

    def __init__(self, scale: float = 1.0):
        self.scale = float(np.clip(scale, MIN_SCALE, 1.0))
        self.pixels_per_second: float | None = None

    def full_size(self, window_size: tuple[int, int]) -> tuple[int, int]:
        w, h = window_size
        return max(1, round(w * self.scale)), max(1, round(h * self.scale))

    def interactive_size(self, window_size: tuple[int, int]) -> tuple[int, int]:
        w, h = self.full_size(window_size)
        if self.pixels_per_second is None:
            factor = 0.25
        else:
            factor = math.sqrt(self.pixels_per_second * INTERACTIVE_SECONDS / (w * h))
        factor = float(np.clip(factor, 1.0 / 8.0, 1.0))
        return max(1, round(w * factor)), max(1, round(h * factor))

    def finer(self) -> None:
        self.scale = min(1.0, self.scale * SCALE_STEP)

    def coarser(self) -> None:
        self.scale = max(MIN_SCALE, self.scale / SCALE_STEP)

    def measured(self, pixels: int, seconds: float) -> None:
        if seconds <= 0:
            return
        rate = pixels / seconds
        previous = self.pixels_per_second
        self.pixels_per_second = rate if previous is None else 0.5 * previous + 0.5 * rate


# --- the worker ------------------------------------------------------------------------------

@dataclass
class Job:
    """One requested frame. produce(cancelled) yields blocks (CPU only, worker thread)."""

    key: tuple
    size: tuple[int, int]  # (width, height)
    refine: bool  # full resolution: may be cancelled when the view moves
    produce: Callable[[Callable[[], bool]], Iterator]
    id: int = 0
    cancel: threading.Event = field(default_factory=threading.Event)
    submitted: float = field(default_factory=time.perf_counter)
    textures: tuple | None = None  # (color, depth) being filled, UI thread only
    times: StageTimes = field(default_factory=StageTimes)


@dataclass
class Done:
    pass


@dataclass
class Failed:
    message: str


def one_line(error: BaseException, limit: int = 200) -> str:
    """'Type: message' on one line; a long message keeps its start and its end (onnxruntime puts
    the source location in the middle and the human part last)."""
    text = " ".join(str(error).split()) or "(no message)"
    if len(text) > limit:
        text = f"{text[:limit // 3]} … {text[-(limit - limit // 3):]}"
    return f"{type(error).__name__}: {text}"


class RenderWorker(threading.Thread):
    """Runs jobs one after another; every block (and Done / Failed) goes to `results` as
    (job, item). A job whose `cancel` is set stops before its next block. wake() is called after
    each put (the window passes glfw.post_empty_event so a waiting UI loop wakes up)."""

    def __init__(self, wake: Callable[[], None] = lambda: None):
        super().__init__(name="nerf-view render", daemon=True)
        self.jobs: queue.Queue = queue.Queue()
        self.results: queue.Queue = queue.Queue()
        self.wake = wake
        self._ids = 0

    def submit(self, job: Job) -> Job:
        self._ids += 1
        job.id = self._ids
        self.jobs.put(job)
        return job

    def stop(self, timeout: float = 5.0) -> None:
        self.jobs.put(None)
        self.join(timeout)

    def _put(self, job: Job, item) -> None:
        self.results.put((job, item))
        self.wake()

    def run(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            if job.cancel.is_set():
                continue
            try:
                for block in job.produce(job.cancel.is_set):
                    if job.cancel.is_set():
                        break
                    self._put(job, block)
                else:
                    self._put(job, Done())
            except Exception as error:  # shown in the window, never a crash
                self._put(job, Failed(one_line(error)))


# --- the scripted input ----------------------------------------------------------------------

def load_script(path: str | Path) -> list[dict]:
    """A JSON list of steps (see `Script`); UserError naming the file if unreadable."""
    path = Path(path)
    try:
        steps = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise UserError(f"{path}: cannot read script ({error.strerror})") from None
    except json.JSONDecodeError as error:
        raise UserError(f"{path}: not JSON ({error.msg}, line {error.lineno})") from None
    if not isinstance(steps, list) or not all(isinstance(s, dict) and len(s) >= 1 for s in steps):
        raise UserError(f"{path}: a script is a JSON list of steps like {{\"key\": \"r\"}}")
    for i, step in enumerate(steps):
        if next(iter(step)) not in Script.KINDS:
            raise UserError(f"{path}: step {i}: unknown kind {next(iter(step))!r} "
                            f"(known: {', '.join(Script.KINDS)})")
    return steps


class Script:
    """Feeds scripted input through the same handlers the glfw callbacks use, one event per
    UI-loop iteration. Steps (the first key names the kind):

        {"wait": "frame"}                 until one more frame has been completed
        {"wait": "idle"}                  until the full-resolution frame of the current view shows
        {"sleep": 0.5}                    seconds
        {"drag": [x0, y0, x1, y1], "button": "left"|"right", "shift": false, "steps": 8}
        {"scroll": 2, "at": [x, y]}       scroll steps (> 0 zooms in)
        {"key": "r"}                      any key of Controls.KEYS, or "r"
        {"screenshot": "path.png"}        the window's pixels as shown
        {"resize": [width, height]}       resize the window
        {"iconify": true} / {"restore": true}
        {"quit": true}
    """

    KINDS = ("wait", "sleep", "drag", "scroll", "key", "screenshot", "resize", "iconify",
             "restore", "quit")

    def __init__(self, steps: list[dict]):
        self.steps = list(steps)
        self.index = 0
        self._events: Iterator | None = None
        self._started = 0.0
        self._frames_at_start = 0

    @property
    def finished(self) -> bool:
        return self.index >= len(self.steps)

    def tick(self, app: "App") -> None:
        """Advance the current step by at most one event."""
        if self.finished:
            return
        step = self.steps[self.index]
        if self._events is None:
            self._started = time.perf_counter()
            self._frames_at_start = app.frames
            self._events = self._run(step, app)
        if time.perf_counter() - self._started > SCRIPT_STEP_TIMEOUT:
            raise UserError(f"script step {self.index} ({step}) did not finish in "
                            f"{SCRIPT_STEP_TIMEOUT:.0f} s")
        if next(self._events, StopIteration) is StopIteration:
            self.index += 1
            self._events = None

    def _run(self, step: dict, app: "App") -> Iterator[None]:
        kind = next(iter(step))
        if kind == "wait":
            until = step["wait"]
            while not (app.frames > self._frames_at_start if until == "frame" else app.idle()):
                if app.failed_key is not None and until == "idle":
                    return  # an error is on screen: nothing more will come
                yield
        elif kind == "sleep":
            end = time.perf_counter() + float(step["sleep"])
            while time.perf_counter() < end:
                yield
        elif kind == "drag":
            x0, y0, x1, y1 = (float(v) for v in step["drag"])
            n = max(1, int(step.get("steps", 8)))
            button, shift = step.get("button", "left"), bool(step.get("shift", False))
            app.controls.cursor(x0, y0)
            app.controls.mouse_button(button, True, shift, x0, y0)
            yield
            for i in range(1, n + 1):
                app.controls.cursor(x0 + (x1 - x0) * i / n, y0 + (y1 - y0) * i / n)
                yield
            app.controls.mouse_button(button, False, shift, x1, y1)
        elif kind == "scroll":
            x, y = step.get("at", [app.window_size[0] / 2, app.window_size[1] / 2])
            app.controls.scroll(float(step["scroll"]), float(x), float(y))
        elif kind == "key":
            app.command(app.controls.key(str(step["key"])))
        elif kind == "screenshot":
            app.request_screenshot(Path(step["screenshot"]))
            while app.pending_screenshot is not None:
                yield
        elif kind == "resize":
            app.resize_window(*(int(v) for v in step["resize"]))
            yield
        elif kind == "iconify":
            app.iconify(True)
            yield
        elif kind == "restore":
            app.iconify(False)
            yield
        elif kind == "quit":
            app.command("quit")


# --- the window ------------------------------------------------------------------------------

@dataclass
class AppOptions:
    """Window options. width/height: window size (default: the model's size scaled to about
    640 pixels); scale: render resolution / window resolution (default: the model's own
    resolution for scenes, 1 for images); the rest as in viewer.headless.RenderSettings."""

    width: int | None = None
    height: int | None = None
    scale: float | None = None
    chunk: int = DEFAULT_CHUNK
    samples: int | None = None
    block_samples: int = DEFAULT_BLOCK_SAMPLES
    early_stop: float | None = 1e-3
    bake: bool = True
    bake_threshold: float | None = None  # None: the bake's default (viewer/bake.py)
    screenshot_dir: Path = Path(".")
    max_frames: int | None = None
    azimuth: float | None = None
    elevation: float | None = None
    radius: float | None = None
    title: str = "nerf-view"


@dataclass
class AppStats:
    frames: int = 0
    last_size: tuple[int, int] = (0, 0)
    last_seconds: float = 0.0
    last_times: StageTimes = field(default_factory=StageTimes)
    errors: list[str] = field(default_factory=list)
    screenshots: list[Path] = field(default_factory=list)
    title: str = ""  # the window title when it closed


def _window_size(metadata: dict, options: AppOptions) -> tuple[int, int]:
    H, W = int(metadata["height"]), int(metadata["width"])
    if options.width and options.height:
        return options.width, options.height
    if options.width:
        return options.width, max(1, round(options.width * H / W))
    if options.height:
        return max(1, round(options.height * W / H)), options.height
    factor = 640.0 / max(H, W)
    return max(64, round(W * factor)), max(64, round(H * factor))


def _glfw_error(glfw) -> str:
    code, description = glfw.get_error()
    if not code:
        return "unknown glfw error"
    if isinstance(description, bytes):
        return description.decode(errors="replace")
    return str(description)


def _egl_context_is_current() -> bool:
    """Whether this thread has an EGL context current (e.g. viewer.gl.create_context's): then
    glXMakeCurrent fails with BadAccess and Xlib's default handler exits the process."""
    import ctypes

    try:
        egl = ctypes.CDLL("libEGL.so.1")
    except OSError:
        return False  # no EGL on this system, so none is current
    egl.eglGetCurrentContext.restype = ctypes.c_void_p
    return bool(egl.eglGetCurrentContext())


class App:
    """One window on one model (export.runtime.OnnxModel). Use `run()`; see `run_app`."""

    def __init__(self, model, options: AppOptions = AppOptions(), script: list[dict] | None = None):
        import glfw

        from viewer.gl import NEEDS

        self.glfw = glfw
        self.model = model
        self.options = options
        self.metadata = model.metadata
        self.stats = AppStats()
        self.script = Script(script) if script else None
        if _egl_context_is_current():
            raise UserError("an EGL (headless) OpenGL context is current in this thread: GLX "
                            "cannot make the window's context current here (Xlib would exit the "
                            "process); open the window from another thread or process")
        glfw.ERROR_REPORTING = "ignore"  # failures are checked and reported as one line
        if not glfw.init():
            reason = _glfw_error(glfw)
            raise UserError(f"cannot open a window: {reason}. Window mode needs a display; "
                            "use --headless, or run under Xvfb (xvfb-run -s '-screen 0 "
                            "1280x720x24' nerf-view ...)")
        try:
            self._open_window(NEEDS)
        except BaseException:
            glfw.terminate()
            raise

    # --- set-up ------------------------------------------------------------------------------
    def _open_window(self, needs: str) -> None:
        import moderngl

        glfw = self.glfw
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 4)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        width, height = _window_size(self.metadata, self.options)
        self.window = glfw.create_window(width, height, self.options.title, None, None)
        if not self.window:
            raise UserError(f"cannot create an OpenGL 4.3 core window ({_glfw_error(glfw)}); "
                            f"the viewer needs {needs}")
        glfw.make_context_current(self.window)
        glfw.swap_interval(1)
        try:
            self.ctx = moderngl.create_context(require=430)
        except Exception as error:
            reason = " ".join(str(error).split())
            raise UserError(f"cannot use the window's OpenGL context ({reason}); "
                            f"the viewer needs {needs}") from None
        self._set_up_rendering()
        self._connect_callbacks()

    def _set_up_rendering(self) -> None:
        from viewer.display import Display

        self.display = Display(self.ctx, smooth=True)
        self.window_size = tuple(self.glfw.get_framebuffer_size(self.window))
        H, W = int(self.metadata["height"]), int(self.metadata["width"])
        if self.model.is_image:
            from viewer.image_view import ImageViewState

            self.image_view = ImageViewState((H, W), self.window_size)
            self.target = ImageTarget(self.image_view)
            self.background = IMAGE_BACKGROUND
            self.samples_per_pixel = 1
            default_scale = 1.0
        else:
            from viewer.pipeline import (GpuStage, ScenePipeline, onnx_infer, orbit_camera,
                                         scene_infer)

            self.pipeline = ScenePipeline(self.metadata, onnx_infer(self.model, self.options.chunk),
                                          self.options.samples, self.options.block_samples)
            self.pipeline.infer = scene_infer(self.model, self.options.chunk,
                                              self.pipeline.depths, self.options.early_stop,
                                              self.options.bake,
                                              bake_threshold=self.options.bake_threshold)
            self.gpu = GpuStage(self.ctx)
            camera = orbit_camera(self.metadata)  # R returns to the first training pose
            if self.options.radius is not None:
                camera.radius = float(self.options.radius)
            if self.options.azimuth is not None:
                camera.azimuth = float(self.options.azimuth)
            if self.options.elevation is not None:
                camera.elevation = float(np.clip(self.options.elevation, -89.0, 89.0))
            self.camera = camera
            self.target = SceneTarget(camera)
            self.background = self.pipeline.background
            self.samples_per_pixel = self.pipeline.n_samples
            default_scale = min(1.0, max(H, W) / max(self.window_size))
        self._update_pan_speed()
        self.controls = Controls(self.target)
        self.progressive = Progressive(self.options.scale or default_scale)
        self.mode = "rgb"
        self.frames = 0
        self.active: Job | None = None  # the job whose blocks are being composited
        self.shown: Job | None = None  # the job on screen
        self.failed_key: tuple | None = None
        self.error: str | None = None
        self.pending_screenshot: Path | None = None
        self.minimised = False
        self.quit = False
        self.dirty = True
        self._last_state = None
        self._moved_at = -math.inf
        self._screenshots = 0
        self.worker = RenderWorker(wake=self.glfw.post_empty_event)
        self.worker.start()

    def _update_pan_speed(self) -> None:
        if self.model.is_image:
            self.image_view.resize(self.window_size)
            return
        w, h = self.window_size
        if w > 0 and h > 0:  # 1/fx: a pan drag moves the look-at point with the mouse
            self.camera.pan_speed = 1.0 / self.pipeline.intrinsics(h, w)[0, 0]

    def _connect_callbacks(self) -> None:
        glfw, window = self.glfw, self.window
        buttons = {glfw.MOUSE_BUTTON_LEFT: "left", glfw.MOUSE_BUTTON_RIGHT: "right",
                   glfw.MOUSE_BUTTON_MIDDLE: "middle"}
        keys = {glfw.KEY_ESCAPE: "escape", glfw.KEY_Q: "q", glfw.KEY_R: "r", glfw.KEY_S: "s",
                glfw.KEY_1: "1", glfw.KEY_2: "2", glfw.KEY_3: "3", glfw.KEY_KP_1: "1",
                glfw.KEY_KP_2: "2", glfw.KEY_KP_3: "3", glfw.KEY_EQUAL: "+",
                glfw.KEY_KP_ADD: "+", glfw.KEY_MINUS: "-", glfw.KEY_KP_SUBTRACT: "-"}

        def cursor_scale():  # window coordinates -> framebuffer pixels (HiDPI)
            ww, wh = glfw.get_window_size(window)
            fw, fh = self.window_size
            return (fw / ww if ww else 1.0), (fh / wh if wh else 1.0)

        def position():
            x, y = glfw.get_cursor_pos(window)
            sx, sy = cursor_scale()
            return x * sx, y * sy

        def on_button(_, button, action, mods):
            if button in buttons:
                self.controls.mouse_button(buttons[button], action == glfw.PRESS,
                                           bool(mods & glfw.MOD_SHIFT), *position())

        def on_cursor(_, x, y):
            sx, sy = cursor_scale()
            self.controls.cursor(x * sx, y * sy)

        def on_scroll(_, dx, dy):
            self.controls.scroll(dy, *position())

        def on_key(_, key, scancode, action, mods):
            if action == glfw.PRESS or (action == glfw.REPEAT and key in (
                    glfw.KEY_EQUAL, glfw.KEY_KP_ADD, glfw.KEY_MINUS, glfw.KEY_KP_SUBTRACT)):
                if key in keys:
                    self.command(self.controls.key(keys[key]))

        def on_framebuffer(_, width, height):
            self.window_size = (width, height)
            if width > 0 and height > 0:
                self._update_pan_speed()
            self.dirty = True

        def on_iconify(_, iconified):
            self.minimised = bool(iconified)
            self.dirty = True

        def on_refresh(_):
            self.dirty = True

        glfw.set_mouse_button_callback(window, on_button)
        glfw.set_cursor_pos_callback(window, on_cursor)
        glfw.set_scroll_callback(window, on_scroll)
        glfw.set_key_callback(window, on_key)
        glfw.set_framebuffer_size_callback(window, on_framebuffer)
        glfw.set_window_iconify_callback(window, on_iconify)
        glfw.set_window_refresh_callback(window, on_refresh)
        self._callbacks = (on_button, on_cursor, on_scroll, on_key, on_framebuffer, on_iconify,
                           on_refresh)  # keep them alive

    # --- commands ----------------------------------------------------------------------------
    def command(self, command: str | None) -> None:
        if command is None:
            return
        if command == "quit":
            self.quit = True
        elif command == "screenshot":
            self._screenshots += 1
            stamp = time.strftime("%Y%m%d-%H%M%S")
            self.request_screenshot(self.options.screenshot_dir /
                                    f"nerf-view-{stamp}-{self._screenshots}.png")
        elif command == "finer":
            self.progressive.finer()
        elif command == "coarser":
            self.progressive.coarser()
        elif command.startswith("mode "):
            self.mode = command.split()[1]
        self.dirty = True

    def request_screenshot(self, path: Path) -> None:
        self.pending_screenshot = Path(path)
        self.dirty = True

    def resize_window(self, width: int, height: int) -> None:
        self.glfw.set_window_size(self.window, width, height)

    def iconify(self, iconified: bool) -> None:
        (self.glfw.iconify_window if iconified else self.glfw.restore_window)(self.window)

    # --- rendering ---------------------------------------------------------------------------
    def _render_size(self, moving: bool) -> tuple[int, int]:
        return (self.progressive.interactive_size(self.window_size) if moving
                else self.progressive.full_size(self.window_size))

    def _key(self, size: tuple[int, int]) -> tuple:
        return (self.target.state(), size)

    def idle(self) -> bool:
        """Nothing moving or rendering, and the full-resolution frame of this view is shown."""
        if self.minimised or 0 in self.window_size:
            return self.active is None
        full = self._key(self.progressive.full_size(self.window_size))
        return (self.active is None and not self.controls.dragging
                and self.shown is not None and self.shown.key == full)

    def _produce(self, size: tuple[int, int]):
        width, height = size
        if self.model.is_image:
            from viewer.image_view import ImageViewState, view_rgba

            view = ImageViewState(self.image_view.image_hw, self.image_view.window_size)
            view.centre, view.zoom = self.image_view.centre.copy(), self.image_view.zoom
            model, chunk = self.model, self.options.chunk

            def produce(cancelled):
                start = time.perf_counter()
                rgba = view_rgba(model, view, width, height, chunk, cancelled)
                if rgba is not None:
                    yield ("rgba", rgba, time.perf_counter() - start)

            return produce
        pose = self.camera.pose()
        pipeline = self.pipeline
        K = pipeline.intrinsics(height, width)
        return lambda cancelled: pipeline.blocks(pose, height, width, K)

    def _request(self) -> None:
        """Start the frame the current view needs, if it is not on screen or under way."""
        if self.minimised or 0 in self.window_size:
            return
        now = time.perf_counter()
        state = self.target.state()
        if state != self._last_state:
            self._last_state = state
            self._moved_at = now
        moving = self.controls.dragging or now - self._moved_at < SETTLE_SECONDS
        key = self._key(self._render_size(moving))
        full_key = self._key(self.progressive.full_size(self.window_size))
        if self.shown is not None and self.shown.key in (key, full_key):
            if self.active is not None and self.active.refine and self.active.key != self.shown.key:
                self._cancel_active()  # the screen already has this view
            return
        if self.active is not None:
            if self.active.key == key:
                return
            if not self.active.refine:
                return  # let the reduced frame finish: it is quick and keeps the motion visible
            self._cancel_active()
        if key == self.failed_key:
            return
        size = key[1]
        job = Job(key, size, refine=not moving or key == full_key, produce=self._produce(size))
        self.active = self.worker.submit(job)

    def _cancel_active(self) -> None:
        self.active.cancel.set()
        self._release_textures(self.active.textures)
        self.active = None

    def _release_textures(self, textures) -> None:
        if textures is not None and (self.shown is None or textures is not self.shown.textures):
            for texture in textures:
                texture.release()

    def _textures_for(self, job: Job):
        if job.textures is None:
            width, height = job.size
            color = self.ctx.texture((width, height), 4, dtype="f4")
            depth = self.ctx.texture((width, height), 1, dtype="f4")
            job.textures = (color, depth)
        return job.textures

    def _drain(self) -> None:
        """Composite what the worker finished (UI thread: the GL context lives here)."""
        while True:
            try:
                job, item = self.worker.results.get_nowait()
            except queue.Empty:
                return
            if job is not self.active:
                continue  # cancelled or superseded
            if isinstance(item, Failed):
                self.error = item.message
                self.stats.errors.append(item.message)
                self.failed_key = job.key
                self._release_textures(job.textures)
                self.active = None
                self.dirty = True
            elif isinstance(item, Done):
                self._finish(job)
            elif isinstance(item, tuple) and item[0] == "rgba":
                color, _ = self._textures_for(job)
                color.write(item[1].tobytes())
                job.times.inference += item[2]
            else:  # a SampleBlock
                color, depth = self._textures_for(job)
                self.gpu.composite_to_textures(item, color, depth)
                job.times.add(item.times)

    def _finish(self, job: Job) -> None:
        self._textures_for(job)  # a 0-block frame still gets (empty) textures
        previous = self.shown
        self.shown, self.active = job, None
        if previous is not None and previous.textures is not job.textures:
            for texture in previous.textures or ():
                texture.release()
        seconds = time.perf_counter() - job.submitted
        width, height = job.size
        self.progressive.measured(width * height, max(job.times.total, 1e-6))
        self.frames += 1
        self.error = None
        self.failed_key = None
        self.stats.frames = self.frames
        self.stats.last_size, self.stats.last_seconds = job.size, seconds
        self.stats.last_times = job.times
        self.dirty = True
        if self.options.max_frames and self.frames >= self.options.max_frames:
            self.quit = True

    def _title(self) -> str:
        parts = [self.options.title, self.model.path.name]
        if getattr(self.model, "precision", "fp32") != "fp32":
            parts.append(self.model.precision)  # e.g. int8: say it, it is an approximation
        if self.shown is not None:
            width, height = self.shown.size
            parts += [f"{width}×{height}", f"{1e3 * self.stats.last_seconds:.0f} ms",
                      f"{self.samples_per_pixel} spp"]
        if self.active is not None:
            parts.append("refining" if self.active.refine else "moving")
        if not self.model.is_image:
            parts.append(self.mode)
        if self.error:
            parts.append(f"error: {self.error}")
        return " · ".join(parts)

    def _paint(self) -> None:
        """Draw the frame on screen into the bound framebuffer, over the whole window."""
        width, height = self.window_size
        self.ctx.viewport = (0, 0, width, height)
        self.ctx.clear(*self.background)
        if self.shown is not None and self.shown.textures is not None:
            color, depth = self.shown.textures
            pipeline = getattr(self, "pipeline", None)
            self.display.draw(color, depth, "rgb" if self.model.is_image else self.mode,
                              pipeline.near if pipeline else 0.0,
                              pipeline.far if pipeline else 1.0, self.background)

    def _draw(self) -> None:
        width, height = self.window_size
        if self.minimised or width == 0 or height == 0:
            return
        self.ctx.screen.use()
        self._paint()
        if self.pending_screenshot is not None:
            self._save_screenshot(self.pending_screenshot)
            self.pending_screenshot = None
            self.ctx.screen.use()
        self.glfw.swap_buffers(self.window)

    def _save_screenshot(self, path: Path) -> None:
        """The window's picture, painted again into an offscreen framebuffer (reading the
        default framebuffer is GL_INVALID_OPERATION in moderngl's core-profile path)."""
        from PIL import Image

        width, height = self.window_size
        target = self.ctx.renderbuffer((width, height), 4)
        framebuffer = self.ctx.framebuffer(color_attachments=[target])
        try:
            framebuffer.use()
            self._paint()
            data = framebuffer.read(viewport=(0, 0, width, height), components=3)
        finally:
            framebuffer.release()
            target.release()
        pixels = np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)[::-1]  # bottom-up
        try:
            with atomic_path(path) as tmp:
                Image.fromarray(pixels).save(tmp)
        except UserError as error:
            self.error = str(error)
            return
        self.stats.screenshots.append(path)
        print(f"screenshot -> {path}", flush=True)

    def run(self) -> AppStats:
        glfw = self.glfw
        title = None
        try:
            while not self.quit and not glfw.window_should_close(self.window):
                if self.script is not None:
                    self.script.tick(self)
                    if self.script.finished and self.options.max_frames is None:
                        self.script = None
                        self.quit = True
                        continue
                self._drain()
                self._request()
                if self.dirty:
                    self._draw()
                    self.dirty = False
                if self._title() != title:
                    title = self.stats.title = self._title()
                    glfw.set_window_title(self.window, title)
                error = self.ctx.error
                if error != "GL_NO_ERROR":
                    self.error = error
                    self.stats.errors.append(error)
                if self.script is not None or self.controls.dragging:
                    glfw.wait_events_timeout(0.01)
                else:
                    glfw.wait_events_timeout(0.1)
        finally:
            self.close()
        return self.stats

    def close(self) -> None:
        if self.active is not None:
            self.active.cancel.set()
        self.worker.stop(timeout=5.0)
        self.glfw.destroy_window(self.window)
        self.glfw.terminate()


def run_app(model, options: AppOptions = AppOptions(),
            script: list[dict] | None = None) -> AppStats:
    """Open the window on `model` (export.runtime.OnnxModel) and run until quit. script: steps
    as `Script` documents (drives input without a person; quits at its end unless max_frames)."""
    return App(model, options, script).run()

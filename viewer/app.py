"""The glfw window: an orbit camera (scene models) or pan/zoom (image models), live.

Threads: the UI thread owns glfw and the GL context (GL contexts are bound to one thread): it
maps input to the camera (viewer.controls), composites finished blocks into the frame's textures
(viewer.compositor) and draws them (viewer.display). A viewer.worker.RenderWorker thread runs the
CPU half of the pipeline (rays + onnxruntime) for one requested camera state at a time.
Progressive (viewer.progressive): while the view changes (Motion), frames are requested at a
reduced resolution and with fewer samples a ray (RenderSettings.moving_samples); once it has
been still for SETTLE_SECONDS the full frame follows (cancelled between blocks if the view
moves again). The last complete frame stays on screen
until the next one is done. `--script` input goes through the same handlers (viewer.script).

Length (~650 lines): everything here touches glfw or the GL context (window, callbacks, frame upload, draw,
title); the pure parts already live in controls, progressive (frame sizes, Motion), worker and
script, and every method is short. What is left would split only by cutting the App's state
across files.
"""

from __future__ import annotations

import ctypes
import queue
import time
from dataclasses import dataclass, field
from pathlib import Path

import glfw
import moderngl
import numpy as np
from PIL import Image

from export.format.errors import UserError, atomic_path
from viewer.camera import OrbitCamera
from viewer.camera_path import KeyframeRecorder
from viewer.compositor import Compositor, make_textures
from viewer.controls import Controls, image_target, scene_target
from viewer.display import Display
from viewer.gl import NEEDS
from viewer.image_view import ImageViewState, view_rgba
from viewer.pipeline import (RenderSettings, ScenePipeline, StageTimes, moving_samples_for,
                             orbit_camera)
from viewer.progressive import Motion, Progressive
from viewer.script import Script
from viewer.worker import Done, Failed, Job, RenderWorker

IMAGE_BACKGROUND = (0.12, 0.12, 0.12)

_BUTTONS = {glfw.MOUSE_BUTTON_LEFT: "left", glfw.MOUSE_BUTTON_RIGHT: "right",
            glfw.MOUSE_BUTTON_MIDDLE: "middle"}
_KEYS = {glfw.KEY_ESCAPE: "escape", glfw.KEY_Q: "q", glfw.KEY_R: "r", glfw.KEY_S: "s",
         glfw.KEY_1: "1", glfw.KEY_2: "2", glfw.KEY_3: "3", glfw.KEY_KP_1: "1",
         glfw.KEY_KP_2: "2", glfw.KEY_KP_3: "3", glfw.KEY_EQUAL: "+",
         glfw.KEY_KP_ADD: "+", glfw.KEY_MINUS: "-", glfw.KEY_KP_SUBTRACT: "-",
         glfw.KEY_K: "k", glfw.KEY_P: "p", glfw.KEY_W: "w"}
_REPEATING = (glfw.KEY_EQUAL, glfw.KEY_KP_ADD, glfw.KEY_MINUS, glfw.KEY_KP_SUBTRACT)
"""Keys that act again while held (+/-)."""


@dataclass
class AppOptions:
    """Window options. width/height: window size (default: the model's size scaled to about
    640 pixels); scale: render resolution / window resolution (default 1: the full size
    follows the window; +/- change it); render: how scenes are rendered (the window's
    defaults, RenderSettings.for_window; its chunk also sets image models' chunk)."""

    width: int | None = None
    height: int | None = None
    scale: float | None = None
    render: RenderSettings = field(default_factory=RenderSettings.for_window)
    screenshot_dir: Path = Path(".")
    max_frames: int | None = None
    azimuth: float | None = None
    elevation: float | None = None
    radius: float | None = None
    title: str = "nerf-view"


@dataclass
class ShownFrame:
    """One frame that reached the screen (perf_counter seconds): view_at, when the view it
    shows last changed; shown_at, when it was composited and drawn. For a full-size frame after
    a move, shown_at − view_at is the time from the camera stopping to the refined picture."""

    shown_at: float
    view_at: float
    size: tuple[int, int]
    full: bool  # the full size (window × scale) of the view still current when it showed
    samples: int = 1  # a ray's (a moving frame's may be fewer: RenderSettings.moving_samples)


@dataclass
class AppStats:
    """What a window did, returned by run_app. moves: when each camera move began (the first
    view change after SETTLE_SECONDS without one); timeline: every frame shown, in order
    (bench/bench_window.py reads both: first picture after a move, refined picture after it)."""

    frames: int = 0
    last_size: tuple[int, int] = (0, 0)
    last_seconds: float = 0.0
    last_times: StageTimes = field(default_factory=StageTimes)
    errors: list[str] = field(default_factory=list)
    screenshots: list[Path] = field(default_factory=list)
    title: str = ""  # the window title when it closed
    moves: list[float] = field(default_factory=list)
    timeline: list[ShownFrame] = field(default_factory=list)
    cancelled: int = 0  # jobs cancelled: refinements a move overtook, frames gone stale


@dataclass
class ImagePixels:
    """A whole frame of an image model: rgba [w·h, 4] float32 (r, g, b, inside), row-major;
    seconds: evaluating it."""

    rgba: np.ndarray
    seconds: float


def scene_setup(model, options: AppOptions) -> tuple[ScenePipeline, OrbitCamera]:
    """What the window renders a scene model with, GL-free: the pipeline of options.render
    (baking when asked) and the orbit camera at its start (R returns to the first training
    pose). Runs before any frame; tests/viewer/test_torch_free.py runs it without a display."""
    pipeline = ScenePipeline.for_model(model, options.render)
    camera = orbit_camera(model.metadata, options.azimuth, options.elevation, options.radius)
    return pipeline, camera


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


def _glfw_error() -> str:
    code, description = glfw.get_error()
    if not code:
        return "unknown glfw error"
    if isinstance(description, bytes):
        return description.decode(errors="replace")
    return str(description)


def _egl_context_is_current() -> bool:
    """Whether this thread has an EGL context current (e.g. viewer.gl.create_context's): then
    glXMakeCurrent fails with BadAccess and Xlib's default handler exits the process."""
    try:
        egl = ctypes.CDLL("libEGL.so.1")
    except OSError:
        return False  # no EGL on this system, so none is current
    egl.eglGetCurrentContext.restype = ctypes.c_void_p
    return bool(egl.eglGetCurrentContext())


def _init_glfw() -> None:
    if _egl_context_is_current():
        raise UserError("an EGL (headless) OpenGL context is current in this thread: GLX "
                        "cannot make the window's context current here (Xlib would exit the "
                        "process); open the window from another thread or process")
    glfw.ERROR_REPORTING = "ignore"  # failures are checked and reported as one line
    if not glfw.init():
        raise UserError(f"cannot open a window: {_glfw_error()}. Window mode needs a display; "
                        "use --headless, or run under Xvfb (xvfb-run -s '-screen 0 "
                        "1280x720x24' nerf-view ...)")


def _open_window(size: tuple[int, int], title: str):
    """(glfw window, moderngl context) of an OpenGL 4.3 core window, its context current."""
    glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 4)
    glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
    glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
    glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
    window = glfw.create_window(*size, title, None, None)
    if not window:
        raise UserError(f"cannot create an OpenGL 4.3 core window ({_glfw_error()}); "
                        f"the viewer needs {NEEDS}")
    glfw.make_context_current(window)
    glfw.swap_interval(1)
    try:
        ctx = moderngl.create_context(require=430)
    except Exception as error:
        reason = " ".join(str(error).split())
        raise UserError(f"cannot use the window's OpenGL context ({reason}); "
                        f"the viewer needs {NEEDS}") from None
    return window, ctx


class App:
    """One window on one model (export.format.runtime.OnnxModel). Use `run()`; see `run_app`."""

    def __init__(self, model, options: AppOptions | None = None,
                 script: list[dict] | None = None):
        self.model = model
        self.options = options = AppOptions() if options is None else options
        self.metadata = model.metadata
        self.stats = AppStats()
        self.script = Script(script) if script else None
        _init_glfw()
        try:
            self.window, self.ctx = _open_window(_window_size(self.metadata, options),
                                                 options.title)
            self._set_up_rendering()
            self._connect_callbacks()
        except BaseException:
            glfw.terminate()
            raise

    # --- set-up ------------------------------------------------------------------------------
    def _set_up_rendering(self) -> None:
        self.display = Display(self.ctx, smooth=True)
        self.window_size = tuple(glfw.get_framebuffer_size(self.window))
        default_scale = self._set_up_image() if self.model.is_image else self._set_up_scene()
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
        self.motion = Motion()
        self.stats.moves = self.motion.moves
        self._screenshots = 0
        self.worker = RenderWorker(wake=glfw.post_empty_event)
        self.worker.start()

    def _set_up_image(self) -> float:
        """Pan/zoom over the image; returns the default render scale (the window's own)."""
        self.pipeline = self.moving_pipeline = self.compositor = self.path = None
        self.image_view = ImageViewState((int(self.metadata["height"]),
                                          int(self.metadata["width"])), self.window_size)
        self.target = image_target(self.image_view)
        self.background = IMAGE_BACKGROUND
        return 1.0

    def _set_up_scene(self) -> float:
        """The pipeline, compositor and orbit camera; returns the default render scale (the
        window's own: the full size follows the window, +/- choose the scale)."""
        self.pipeline, self.camera = scene_setup(self.model, self.options)
        self.compositor = Compositor(self.ctx)
        self.path = KeyframeRecorder(self.metadata["data_from_world"])
        self.target = scene_target(self.camera, self.path.frame)
        self.background = self.pipeline.background
        self.moving_pipeline = self.pipeline.with_samples(moving_samples_for(
            self.pipeline.n_samples, self.options.render.moving_samples))
        return 1.0

    def _update_pan_speed(self) -> None:
        if self.model.is_image:
            self.image_view.resize(self.window_size)
            return
        w, h = self.window_size
        if w > 0 and h > 0:  # 1/fx: a pan drag moves the look-at point with the mouse
            self.camera.pan_speed = 1.0 / self.pipeline.intrinsics(h, w)[0, 0]

    def _connect_callbacks(self) -> None:
        callbacks = ((glfw.set_mouse_button_callback, self._on_button),
                     (glfw.set_cursor_pos_callback, self._on_cursor),
                     (glfw.set_scroll_callback, self._on_scroll),
                     (glfw.set_key_callback, self._on_key),
                     (glfw.set_framebuffer_size_callback, self._on_framebuffer),
                     (glfw.set_window_iconify_callback, self._on_iconify),
                     (glfw.set_window_refresh_callback, self._on_refresh))
        for connect, callback in callbacks:
            connect(self.window, callback)
        self._callbacks = callbacks  # keep the bound methods alive while glfw holds them

    # --- glfw callbacks (window coordinates -> framebuffer pixels, glfw codes -> names) ---------
    def _cursor_scale(self) -> tuple[float, float]:
        """Framebuffer pixels per window coordinate (HiDPI)."""
        ww, wh = glfw.get_window_size(self.window)
        fw, fh = self.window_size
        return (fw / ww if ww else 1.0), (fh / wh if wh else 1.0)

    def _cursor_position(self) -> tuple[float, float]:
        x, y = glfw.get_cursor_pos(self.window)
        sx, sy = self._cursor_scale()
        return x * sx, y * sy

    def _on_button(self, _, button, action, mods) -> None:
        if button in _BUTTONS:
            self.controls.mouse_button(_BUTTONS[button], action == glfw.PRESS,
                                       bool(mods & glfw.MOD_SHIFT), *self._cursor_position())

    def _on_cursor(self, _, x, y) -> None:
        sx, sy = self._cursor_scale()
        self.controls.cursor(x * sx, y * sy)

    def _on_scroll(self, _, dx, dy) -> None:
        self.controls.scroll(dy, *self._cursor_position())

    def _on_key(self, _, key, scancode, action, mods) -> None:
        pressed = action == glfw.PRESS or (action == glfw.REPEAT and key in _REPEATING)
        if pressed and key in _KEYS:
            self.command(self.controls.key(_KEYS[key]))

    def _on_framebuffer(self, _, width, height) -> None:
        self.window_size = (width, height)
        if width > 0 and height > 0:
            self._update_pan_speed()
        self.dirty = True

    def _on_iconify(self, _, iconified) -> None:
        self.minimised = bool(iconified)
        self.dirty = True

    def _on_refresh(self, _) -> None:
        self.dirty = True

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
        elif command.startswith("path "):
            self._path_command(command.split()[1])
        self.dirty = True

    def _path_command(self, what: str) -> None:
        """K, P, W: viewer.camera_path.KeyframeRecorder on the current view and window size (a
        minimised window has none: the recorder says so in the title)."""
        width, height = self.window_size
        if what == "add":
            K = self.pipeline.intrinsics(height, width) if width and height else None
            self.path.add(self.camera.pose(), K, height)
        elif what == "play":
            self.path.play()
        elif what == "write":
            written = self.path.write(self.options.screenshot_dir, width, height)
            if written is not None:
                print(f"camera path -> {written}", flush=True)

    def request_screenshot(self, path: Path) -> None:
        self.pending_screenshot = Path(path)
        self.dirty = True

    def resize_window(self, width: int, height: int) -> None:
        glfw.set_window_size(self.window, width, height)

    def iconify(self, iconified: bool) -> None:
        (glfw.iconify_window if iconified else glfw.restore_window)(self.window)

    # --- requesting frames -------------------------------------------------------------------
    def _render_size(self, moving: bool) -> tuple[int, int]:
        return (self.progressive.interactive_size(self.window_size) if moving
                else self.progressive.full_size(self.window_size))

    def _key(self, size: tuple[int, int], moving: bool = False) -> tuple:
        """What a frame shows: the view, its size and its samples a ray (a moving frame's
        may be fewer: the still view then refines it even at the same size)."""
        return (self.target.state(), size, self._samples(moving))

    def _samples(self, moving: bool) -> int:
        """Samples a ray of a moving or a still frame (an image model's pixel: 1)."""
        if self.model.is_image:
            return 1
        return (self.moving_pipeline if moving else self.pipeline).n_samples

    def idle(self) -> bool:
        """Nothing moving or rendering, and the full-resolution frame of this view is shown."""
        if self.path is not None and self.path.frame() is not None:
            return False  # a camera path is playing
        if self.minimised or 0 in self.window_size:
            return self.active is None
        full = self._key(self.progressive.full_size(self.window_size))
        return (self.active is None and not self.controls.dragging
                and self.shown is not None and self.shown.key == full)

    def _produce(self, size: tuple[int, int], refine: bool = False):
        """produce(cancelled) of a job: the blocks of the current view at size (w, h), built
        from a snapshot of the view so the worker never reads state the UI thread changes."""
        width, height = size
        if self.model.is_image:
            view = ImageViewState(self.image_view.image_hw, self.image_view.window_size)
            view.centre, view.zoom = self.image_view.centre.copy(), self.image_view.zoom
            model, chunk = self.model, self.options.render.chunk

            def produce(cancelled):
                start = time.perf_counter()
                rgba = view_rgba(model, view, width, height, chunk, cancelled)
                if rgba is not None:
                    yield ImagePixels(rgba, time.perf_counter() - start)

            return produce
        pipeline = self.pipeline if refine else self.moving_pipeline
        pose, K = self.path.view(height, width) or (self.camera.pose(),
                                                    pipeline.intrinsics(height, width))
        # a refinement in short blocks, so a move that cancels it is seen soon (progressive)
        rays = (self.progressive.refine_block_rays(pipeline.rays_per_block()) if refine
                else None)
        return lambda cancelled: pipeline.blocks(pose, height, width, K, rays_per_block=rays)

    def _request(self) -> None:
        """Start the frame the current view needs, if it is not on screen or under way."""
        if self.minimised or 0 in self.window_size:
            return
        still_moving = self.motion.update(self.target.state(), self.controls.dragging,
                                          time.perf_counter())
        # a playing path renders at the full size only: one size per frame, so each frame is
        # rendered once and no reduced or earlier frame's job is in flight when it moves on
        playing = self.path is not None and self.path.playing
        moving = not playing and still_moving
        key = self._key(self._render_size(moving), moving)
        full_key = self._key(self.progressive.full_size(self.window_size))

        def enough(job_key) -> bool:
            # while moving, any reduced frame of this view will do: the interactive size
            # follows the measured speed, and a pixel more or less is not worth another frame
            return job_key in (key, full_key) or (moving and job_key[0] == key[0])

        if self.shown is not None and enough(self.shown.key):
            if self.failed_key is not None and self.failed_key not in (key, full_key):
                # back on a view that rendered: the error was another view's
                self.error = self.failed_key = None
                self.dirty = True
            if self.active is not None and self.active.key != self.shown.key:
                self._cancel_active()  # the screen already has this view: the job is stale
            return
        if self.active is not None:
            if enough(self.active.key):
                return
            if not self.active.refine:
                return  # let the reduced frame finish: it is quick and keeps the motion visible
            self._cancel_active()
        if key == self.failed_key:
            return
        size = key[1]
        # a frame asked for while moving is not cancelled by later moves, even at the full size
        # (a fast model's moving frame can be): else every new cursor position would cancel
        # the last frame, and a drag would show nothing until it stopped
        job = Job(key, size, refine=not moving, produce=self._produce(size, refine=not moving),
                  view_at=self.motion.moved_at)
        self.active = self.worker.submit(job)

    def _cancel_active(self) -> None:
        self.stats.cancelled += 1
        self.active.cancel.set()
        self._release_textures(self.active.textures)
        self.active = None

    # --- receiving blocks --------------------------------------------------------------------
    def _release_textures(self, textures) -> None:
        if textures is not None and (self.shown is None or textures is not self.shown.textures):
            for texture in textures:
                texture.release()

    def _textures_for(self, job: Job):
        if job.textures is None:
            job.textures = make_textures(self.ctx, *job.size)
        return job.textures

    def _drain(self) -> None:
        """Composite what the worker finished (UI thread: the GL context lives here)."""
        while True:
            try:
                job, item = self.worker.results.get_nowait()
            except queue.Empty:
                return
            if job is self.active:  # else cancelled or superseded
                self._receive(job, item)

    def _receive(self, job: Job, item) -> None:
        """One result of the active job: a block to composite, Done, or Failed."""
        if isinstance(item, Failed):
            self.error = item.message
            self.stats.errors.append(item.message)
            self.failed_key = job.key
            self._release_textures(job.textures)
            self.active = None
            self.dirty = True
        elif isinstance(item, Done):
            self._finish(job)
        elif isinstance(item, ImagePixels):
            color, _ = self._textures_for(job)
            color.write(item.rgba.tobytes())
            job.times.inference += item.seconds
        else:  # a viewer.pipeline.SampleBlock
            self.compositor.composite_block(item, textures=self._textures_for(job),
                                            times=item.times)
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
        # the stages' rate in still frames' pixels (what a refinement block is sized from)
        share = job.key[2] / self._samples(moving=False)
        self.progressive.measured(width * height, max(job.times.total, 1e-6),
                                  None if job.refine else seconds, sample_share=share)
        self.frames += 1
        if self.path is not None:  # the path frame in the job's key (scene_target's state)
            self.path.shown(job.key[0][-1])  # moves a playing path on, if it is the one due
        self.error = None
        self.failed_key = None
        self.stats.frames = self.frames
        self.stats.last_size, self.stats.last_seconds = job.size, seconds
        self.stats.last_times = job.times
        full = job.key == self._key(self.progressive.full_size(self.window_size))
        self.stats.timeline.append(ShownFrame(time.perf_counter(), job.view_at, job.size, full,
                                              job.key[2]))
        self.dirty = True
        if self.options.max_frames and self.frames >= self.options.max_frames:
            self.quit = True

    # --- drawing -----------------------------------------------------------------------------
    def _title(self) -> str:
        parts = [self.options.title, self.model.path.name]
        if getattr(self.model, "precision", "fp32") != "fp32":
            parts.append(self.model.precision)  # e.g. int8: say it, it is an approximation
        if self.shown is not None:
            width, height = self.shown.size
            parts += [f"{width}×{height}", f"{1e3 * self.stats.last_seconds:.0f} ms",
                      f"{self.shown.key[2]} spp",
                      f"scale {100 * self.progressive.scale:.0f}% (+/-)"]
        if self.active is not None:
            parts.append("refining" if self.active.refine else "moving")
        if not self.model.is_image:
            parts += [self.mode] + ([self.path.title()] if self.path.title() else [])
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
            pipeline = self.pipeline
            self.display.draw(color, depth, "rgb" if self.model.is_image else self.mode,
                              *(pipeline.depth_shown if pipeline else (0.0, 1.0)),
                              self.background)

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
        glfw.swap_buffers(self.window)

    def _save_screenshot(self, path: Path) -> None:
        """The window's picture, painted again into an offscreen framebuffer (reading the
        default framebuffer is GL_INVALID_OPERATION in moderngl's core-profile path)."""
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

    # --- the loop ----------------------------------------------------------------------------
    def run(self) -> AppStats:
        try:
            while not self.quit and not glfw.window_should_close(self.window):
                self._iterate()
        finally:
            self.close()
        return self.stats

    def _iterate(self) -> None:
        """One UI-loop iteration: script, results, requests, drawing, title, GL errors, wait."""
        if self.script is not None:
            self.script.tick(self)
            if self.script.finished and self.options.max_frames is None:
                self.script = None
                self.quit = True
                return
        self._drain()
        self._request()
        if self.dirty:
            self._draw()
            self.dirty = False
        title = self._title()
        if title != self.stats.title:
            self.stats.title = title
            glfw.set_window_title(self.window, title)
        error = self.ctx.error
        if error != "GL_NO_ERROR":
            self.error = error
            self.stats.errors.append(error)
        busy = self.script is not None or self.controls.dragging
        timeout = 0.01 if busy else 0.1
        due = self.path.due_in() if self.path is not None else None
        if due is not None:  # a playing path: wake when its next frame is due
            timeout = min(timeout, due)
        if timeout > 0:
            glfw.wait_events_timeout(timeout)
        else:
            glfw.poll_events()

    def close(self) -> None:
        if self.active is not None:
            self.active.cancel.set()
        self.worker.stop(timeout=5.0)
        glfw.destroy_window(self.window)
        glfw.terminate()


def run_app(model, options: AppOptions | None = None,
            script: list[dict] | None = None) -> AppStats:
    """Open the window on `model` (export.format.runtime.OnnxModel) and run until quit.
    script: steps as viewer.script.Script documents (drives input without a person; quits at its
    end unless max_frames)."""
    return App(model, options, script).run()

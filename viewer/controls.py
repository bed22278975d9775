"""Window input, GL-free: what a drag, a scroll or a key does, mapped to the thing on screen.

The window translates glfw's codes into names ("left", "r", "+") and calls `Controls`; Controls
moves the target (`scene_target`: an OrbitCamera; `image_target`: an ImageViewState) and turns
keys into commands for the app. Unit-tested without a window (tests/viewer/test_controls.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Target:
    """What the controls move: one callable per gesture. rotate(dx, dy) and pan(dx, dy) take a
    drag in pixels, zoom(steps, x, y) scroll steps at the cursor, reset() goes back to the
    start; state() is a hashable snapshot of what a render depends on. is_image: no depth or
    opacity modes."""

    rotate: Callable[[float, float], None]
    pan: Callable[[float, float], None]
    zoom: Callable[[float, float, float], None]
    reset: Callable[[], None]
    state: Callable[[], tuple]
    is_image: bool


def scene_target(camera, playing: Callable[[], object] | None = None) -> Target:
    """Input -> viewer.camera.OrbitCamera: left-drag rotates, right/shift-drag pans, scroll
    zooms (towards the look-at point, wherever the cursor is). playing: what else the picture
    depends on (the frame of a camera path being played), part of state()."""
    extra = playing or (lambda: None)
    return Target(rotate=camera.rotate, pan=camera.pan,
                  zoom=lambda steps, x, y: camera.zoom(steps), reset=camera.reset,
                  state=lambda: (*np.round(camera.pose(), 12).ravel().tolist(), extra()),
                  is_image=False)


def image_target(view) -> Target:
    """Input -> viewer.image_view.ImageViewState: any drag pans, scroll zooms about the cursor."""
    return Target(rotate=view.pan, pan=view.pan, zoom=view.zoom_at, reset=view.reset,
                  state=view.state, is_image=True)


class Controls:
    """Maps window events (already translated from glfw codes) to the target and to commands.

    Coordinates are framebuffer pixels, y down. `key` returns a command for the app
    ("quit", "screenshot", "finer", "coarser", "mode rgb|depth|opacity",
    "path add|play|write": viewer.camera_path.KeyframeRecorder) or None.
    """

    KEYS = {"escape": "quit", "q": "quit", "s": "screenshot", "+": "finer", "-": "coarser",
            "1": "mode rgb", "2": "mode depth", "3": "mode opacity", "k": "path add",
            "p": "path play", "w": "path write"}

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
        if command and command.startswith(("mode", "path")) and self.target.is_image:
            return None  # an image has no depth or opacity, nor cameras
        return command

    @property
    def dragging(self) -> bool:
        return self._drag is not None

"""Scripted window input (`nerf-view --script FILE.json`): drags, keys, waits and screenshots fed
through the same handlers the glfw callbacks use, so tests and demos drive the real window.

`Script` needs of the app (viewer.app.App) only: `controls` (viewer.controls.Controls),
`command(name)`, `frames` (completed frames), `idle()`, `failed_key` (not None while an error is
on screen), `window_size`, `request_screenshot(path)` / `pending_screenshot`,
`resize_window(w, h)` and `iconify(bool)`.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Iterator

from export.format.errors import UserError, read_json

SCRIPT_STEP_TIMEOUT = 120.0
"""Seconds one step may take before the script fails (a wait that never ends)."""


def load_script(path: str | Path) -> list[dict]:
    """A JSON list of steps (see `Script`); UserError naming the file if unreadable."""
    path = Path(path)
    steps = read_json(path, "a script", kind=None)
    if not isinstance(steps, list) or not all(isinstance(s, dict) and len(s) >= 1 for s in steps):
        raise UserError(f"{path}: a script is a JSON list of steps like {{\"key\": \"r\"}}")
    for i, step in enumerate(steps):
        problem = step_problem(step)
        if problem:
            raise UserError(f"{path}: step {i} {json.dumps(step)[:80]}: {problem}")
    return steps


MAX_WINDOW_SIDE = 16384
"""The largest window side a script may ask for (OpenGL's usual maximum texture size)."""


def _number(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _numbers(value, n: int) -> bool:
    return isinstance(value, list) and len(value) == n and all(_number(v) for v in value)


def _side(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and \
        1 <= value <= MAX_WINDOW_SIDE


_STEP_CHECKS = {  # kind -> {key: (check, what it must be)}; the kind's own key first
    "wait": {"wait": (lambda v: v in ("frame", "idle"), '"frame" or "idle"')},
    "sleep": {"sleep": (lambda v: _number(v) and v >= 0, "seconds >= 0")},
    "drag": {"drag": (lambda v: _numbers(v, 4), "[x0, y0, x1, y1] (numbers)"),
             "button": (lambda v: v in ("left", "right"), '"left" or "right"'),
             "shift": (lambda v: isinstance(v, bool), "true or false"),
             "steps": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                       "a positive integer")},
    "scroll": {"scroll": (_number, "a number (> 0 zooms in)"),
               "at": (lambda v: _numbers(v, 2), "[x, y] (numbers)")},
    "key": {"key": (lambda v: isinstance(v, str) and len(v) > 0, "a key name")},
    "screenshot": {"screenshot": (lambda v: isinstance(v, str) and len(v) > 0, "a file name")},
    "resize": {"resize": (lambda v: isinstance(v, list) and len(v) == 2
                          and all(_side(x) for x in v),
                          f"[width, height], whole numbers in 1..{MAX_WINDOW_SIDE}")},
    "iconify": {"iconify": (lambda v: v is True, "true")},
    "restore": {"restore": (lambda v: v is True, "true")},
    "quit": {"quit": (lambda v: v is True, "true")},
}


def step_problem(step: dict) -> str | None:
    """What is wrong with one script step (its kind, a key it does not take, a value), or None."""
    kind = next(iter(step))
    if kind not in _STEP_CHECKS:
        return f"unknown kind {kind!r} (known: {', '.join(_STEP_CHECKS)})"
    checks = _STEP_CHECKS[kind]
    for key, value in step.items():
        if key not in checks:
            return f"{kind} takes no {key!r} (it takes: {', '.join(checks)})"
        check, what = checks[key]
        if not check(value):
            return f"{key} must be {what}, got {json.dumps(value)[:40]}"
    return None


class Script:
    """Feeds scripted input to the app, one event per UI-loop iteration. Steps (the first key
    names the kind):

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

    KINDS = tuple(_STEP_CHECKS)

    def __init__(self, steps: list[dict]):
        self.steps = list(steps)
        self.index = 0
        self._events: Iterator | None = None
        self._started = 0.0
        self._frames_at_start = 0

    @property
    def finished(self) -> bool:
        return self.index >= len(self.steps)

    def tick(self, app) -> None:
        """Advance the current step by at most one event."""
        if self.finished:
            return
        step = self.steps[self.index]
        if self._events is None:
            self._started = time.perf_counter()
            self._frames_at_start = app.frames
            kind = next(iter(step))
            self._events = getattr(self, f"_{kind}")(step, app)
        if time.perf_counter() - self._started > SCRIPT_STEP_TIMEOUT:
            raise UserError(f"script step {self.index} ({step}) did not finish in "
                            f"{SCRIPT_STEP_TIMEOUT:.0f} s")
        if next(self._events, StopIteration) is StopIteration:
            self.index += 1
            self._events = None

    # --- one generator per kind: each `yield` hands one UI-loop iteration back ------------------
    def _wait(self, step: dict, app) -> Iterator[None]:
        until = step["wait"]
        while not (app.frames > self._frames_at_start if until == "frame" else app.idle()):
            if app.failed_key is not None and until == "idle":
                return  # an error is on screen: nothing more will come
            yield

    def _sleep(self, step: dict, app) -> Iterator[None]:
        end = time.perf_counter() + float(step["sleep"])
        while time.perf_counter() < end:
            yield

    def _drag(self, step: dict, app) -> Iterator[None]:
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

    def _scroll(self, step: dict, app) -> Iterator[None]:
        x, y = step.get("at", [app.window_size[0] / 2, app.window_size[1] / 2])
        app.controls.scroll(float(step["scroll"]), float(x), float(y))
        yield from ()

    def _key(self, step: dict, app) -> Iterator[None]:
        app.command(app.controls.key(str(step["key"])))
        yield from ()

    def _screenshot(self, step: dict, app) -> Iterator[None]:
        app.request_screenshot(Path(step["screenshot"]))
        while app.pending_screenshot is not None:
            yield

    def _resize(self, step: dict, app) -> Iterator[None]:
        app.resize_window(*(int(v) for v in step["resize"]))
        yield

    def _iconify(self, step: dict, app) -> Iterator[None]:
        app.iconify(True)
        yield

    def _restore(self, step: dict, app) -> Iterator[None]:
        app.iconify(False)
        yield

    def _quit(self, step: dict, app) -> Iterator[None]:
        app.command("quit")
        yield from ()

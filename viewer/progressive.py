"""Which resolution the window renders next: reduced while the view moves, full once still.

While the view changes, frames are requested at a resolution sized from the measured throughput
so one takes about INTERACTIVE_SECONDS; once the view has been still for the window's settle time
the full resolution (window size × scale: it follows the window, `+`/`-` choose the scale, the
title shows it) follows, in blocks short enough that a move interrupting it is soon seen.
Pure: unit-tested without a window.
"""

from __future__ import annotations

import math

import numpy as np

SETTLE_SECONDS = 0.15
"""The view counts as moving until it has been still this long (then the refinement starts)."""
INTERACTIVE_SECONDS = 0.06
"""Frame-time budget while the view moves. A first picture after a move costs this plus the
window's own latency (the UI loop, the worker hand-off, the draw) and the machine's jitter,
and should stay under 100 ms in the worst move, not only the median (BENCHMARKS.md,
"Session 29": 0.08 s let fern's worst move past it)."""
SCALE_STEP = math.sqrt(2.0)
"""+/- change the render's pixel count by 2×."""
MIN_SCALE = 1.0 / 32.0
REFINE_BLOCK_SECONDS = 0.02
"""A refinement (the full-size frame once the view is still) is rendered in blocks of about
this many seconds: the render thread notices a cancel between blocks only, so a camera move
that interrupts a refinement waits up to one block before its first picture."""
MIN_BLOCK_RAYS = 256
MIN_INTERACTIVE = 1.0 / 16.0
"""The smallest interactive frame per side, as a fraction of the full one: an 800-pixel window
still moves at 50 pixels (a first picture within ~INTERACTIVE_SECONDS at any window size)."""


class Progressive:
    """Which resolution to render: the full one (window × scale) when still, a reduced one
    sized to INTERACTIVE_SECONDS from the measured pixels per second while moving."""

    def __init__(self, scale: float = 1.0):
        self.scale = float(np.clip(scale, MIN_SCALE, 1.0))
        self.pixels_per_second: float | None = None
        """Of every frame's stages (what a refinement block is sized from)."""
        self.moving_pixels_per_second: float | None = None
        """Of the moving frames, from request to shown: a small frame pays the window's fixed
        cost per frame (the worker hand-off, the lookups' setup, one onnxruntime call, the
        draw) that a full-size frame spreads over many pixels, so sizing it from the full
        frames' rate overshoots the budget (fern: 105–142 ms for an 80 ms budget, session 19)."""

    def full_size(self, window_size: tuple[int, int]) -> tuple[int, int]:
        w, h = window_size
        return max(1, round(w * self.scale)), max(1, round(h * self.scale))

    def interactive_size(self, window_size: tuple[int, int]) -> tuple[int, int]:
        w, h = self.full_size(window_size)
        rate = self.moving_pixels_per_second or self.pixels_per_second
        if rate is None:
            factor = 0.25
        else:
            factor = math.sqrt(rate * INTERACTIVE_SECONDS / (w * h))
        factor = float(np.clip(factor, MIN_INTERACTIVE, 1.0))
        return max(1, round(w * factor)), max(1, round(h * factor))

    def refine_block_rays(self, default: int) -> int:
        """Rays per block of a refinement: about REFINE_BLOCK_SECONDS of the measured
        throughput, at most `default` (the pipeline's own), at least MIN_BLOCK_RAYS."""
        if self.pixels_per_second is None:
            return default
        rays = round(self.pixels_per_second * REFINE_BLOCK_SECONDS)
        return int(max(min(MIN_BLOCK_RAYS, default), min(rays, default)))

    def finer(self) -> None:
        self.scale = min(1.0, self.scale * SCALE_STEP)

    def coarser(self) -> None:
        self.scale = max(MIN_SCALE, self.scale / SCALE_STEP)

    def measured(self, pixels: int, seconds: float, moving_seconds: float | None = None,
                 sample_share: float = 1.0) -> None:
        """A frame of `pixels` took `seconds` in its stages; moving_seconds: a moving frame's
        time from request to shown (None: not a moving frame); sample_share: its samples a
        ray over a still frame's (pixels_per_second counts still frames' pixels)."""
        if seconds > 0:
            self.pixels_per_second = _average(self.pixels_per_second,
                                              pixels * sample_share / seconds)
        if moving_seconds is not None and moving_seconds > 0:
            self.moving_pixels_per_second = _average(self.moving_pixels_per_second,
                                                     pixels / moving_seconds)


def _average(previous: float | None, rate: float) -> float:
    return rate if previous is None else 0.5 * previous + 0.5 * rate


class Motion:
    """Whether the view is moving, from its state, the mouse and the clock (perf_counter
    seconds). moved_at: when the view last changed; moves: when each move began (the first
    change after SETTLE_SECONDS without one). A drag counts as moving once it has changed the
    view: pressing the button alone must not replace a refinement under way by a reduced frame
    of the same view."""

    def __init__(self):
        self.moved_at = -math.inf
        self.moves: list[float] = []
        self._state = None
        self._dragging, self._drag_started = False, math.inf

    def update(self, state, dragging: bool, now: float) -> bool:
        """Record the view's state at `now`; whether it is moving."""
        if state != self._state:
            if now - self.moved_at >= SETTLE_SECONDS:
                self.moves.append(now)
            self._state = state
            self.moved_at = now
        if dragging and not self._dragging:
            self._drag_started = now
        self._dragging = dragging
        dragged = dragging and self.moved_at >= self._drag_started
        return dragged or now - self.moved_at < SETTLE_SECONDS

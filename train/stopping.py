"""Stopping a training run cleanly on SIGINT / SIGTERM: the loop (train.fit_scene) writes a
checkpoint, then raises `TrainingInterrupted`, which the CLI turns into exit 130 / 143."""

from __future__ import annotations

import signal
import threading
from pathlib import Path


class TrainingInterrupted(Exception):
    """SIGINT or SIGTERM arrived; the loop wrote `checkpoint` (iteration `iteration`) first."""

    def __init__(self, signum: int, iteration: int, checkpoint: Path | None):
        super().__init__(f"{signal.Signals(signum).name} at iteration {iteration}")
        self.signum, self.iteration, self.checkpoint = signum, iteration, checkpoint

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # what a shell reports: 130 for Ctrl-C, 143 for SIGTERM


class StopSignals:
    """While active (main thread only), SIGINT and SIGTERM set `signum` instead of killing the
    process, so the loop can write a checkpoint first; a second one stops at once."""

    signum: int | None = None

    def __enter__(self) -> "StopSignals":
        self.previous = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self.previous[signum] = signal.signal(signum, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __exit__(self, *exc) -> None:
        for signum, handler in self.previous.items():
            signal.signal(signum, handler)

"""The window's render thread: jobs (one requested frame each) in, blocks out.

The UI thread owns glfw and the GL context (GL contexts are bound to one thread); a
`RenderWorker` runs the CPU half of a frame (rays + onnxruntime) for one job at a time and hands
every block back through a queue, so the UI thread only uploads and composites. A job can be
cancelled between blocks. GL-free: unit-tested without a window (tests/viewer/test_worker.py).
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator

from viewer.pipeline import StageTimes


@dataclass
class Job:
    """One requested frame. produce(cancelled) yields blocks (CPU only, worker thread)."""

    key: tuple
    size: tuple[int, int]  # (width, height)
    refine: bool  # asked for once the view was still: cancelled when the view moves
    produce: Callable[[Callable[[], bool]], Iterator]
    id: int = 0
    cancel: threading.Event = field(default_factory=threading.Event)
    submitted: float = field(default_factory=time.perf_counter)
    view_at: float = float("-inf")  # when the view it renders last changed (perf_counter)
    textures: tuple | None = None  # (color, depth) being filled, UI thread only
    times: StageTimes = field(default_factory=StageTimes)


@dataclass
class Done:
    """The job's last block has been sent."""


@dataclass
class Failed:
    """The job raised; message: `one_line` of the error."""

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

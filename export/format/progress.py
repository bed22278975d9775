"""Progress bars: tqdm on a terminal; in a log (a file, a pipe, CI) one plain line every
LOG_INTERVAL seconds instead of a carriage-return redraw many times a second (a `make demo >
log` grew by ~1 MB of redraws before)."""

from __future__ import annotations

import sys

from tqdm.auto import tqdm

LOG_INTERVAL = 10.0
"""Seconds between two progress lines in a log."""


class _Lines:
    """A stream for tqdm that writes each redraw as one line of its own."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip()
        if line:
            self.stream.write(line + "\n")

    def flush(self) -> None:
        self.stream.flush()


def is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def progress_bar(iterable=None, **kwargs) -> tqdm:
    """tqdm(iterable, **kwargs), or where its stream (default stderr) is not a terminal, the
    same bar printed as a line at most every LOG_INTERVAL seconds (and when it closes).
    disable=None keeps tqdm's meaning: no bar at all where the stream is not a terminal."""
    stream = kwargs.pop("file", None) or sys.stderr
    if kwargs.get("disable") is None and "disable" in kwargs and not is_terminal(stream):
        kwargs["disable"] = True
    if kwargs.get("disable") or is_terminal(stream):
        return tqdm(iterable, file=stream, **kwargs)
    kwargs.update(file=_Lines(stream), mininterval=LOG_INTERVAL, maxinterval=LOG_INTERVAL,
                  miniters=0, dynamic_ncols=False, ncols=100, ascii=True)
    return tqdm(iterable, **kwargs)

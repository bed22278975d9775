"""Process-level settings that make the CPU training loops fast and steady."""

from __future__ import annotations

import ctypes
import sys

_DONE = False


def tune_allocator() -> bool:
    """Keep freed tensor memory in the heap instead of returning it to the OS (glibc only).

    Each training iteration frees and re-allocates the same large activations. By default glibc
    serves big blocks with mmap and unmaps them on free, so every iteration page-faults (and
    zero-fills) them again: measured here, that alone made the bf16 image loop 2× slower, and
    bimodal from run to run (11 vs 23 ms per iteration). Raising the mmap and trim thresholds
    removes it. Returns True when applied.
    """
    global _DONE
    if _DONE:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    ok = libc.mallopt(M_MMAP_THRESHOLD, 1 << 30) == 1 and \
        libc.mallopt(M_TRIM_THRESHOLD, (1 << 31) - 1) == 1
    _DONE = ok
    return ok

"""Settings that make the CPU training loops fast and steady: the allocator, the device, matmul
precision."""

from __future__ import annotations

import contextlib
import ctypes
import sys

import torch

from export.format.errors import UserError

PRECISIONS = ("auto", "fp32", "bf16")
"""auto: bf16 where the hardware multiplies bf16 natively (AMX or AVX512-BF16 on a CPU, any
bf16-capable CUDA GPU), fp32 elsewhere: emulated bf16 is slower than fp32 (BENCHMARKS.md)."""

_DONE = False


def tune_allocator() -> bool:
    """Keep freed tensor memory in the heap instead of returning it to the OS (glibc only).

    Each training iteration frees and re-allocates the same large activations. By default glibc
    serves big blocks with mmap and unmaps them on free, so every iteration page-faults (and
    zero-fills) them again, which made the bf16 image loop slower and its speed bimodal from
    run to run (BENCHMARKS.md, Part 1). Raising the mmap and trim thresholds removes it.
    Returns True when applied.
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


def bf16_is_native(device: str | torch.device) -> bool:
    """Whether `device` multiplies bf16 in hardware (AMX / AVX512-BF16 on CPU)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported()
    return False


def resolve_device(device: str) -> str:
    """The `--device` option's device: auto → cuda where CUDA is available, else cpu; cuda[:N]
    refused where it is not, anything else refused by name."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise UserError(f"--device must be auto, cpu or cuda[:N], got {device!r}")
    return device


def precision_note(precision: str, device: str) -> str:
    """"fp32", "bf16", or "auto → fp32" naming what auto chose on this device (for the
    commands' first line)."""
    chosen = resolve_precision(precision, device)
    return chosen if chosen == precision else f"{precision} → {chosen}"


def resolve_precision(precision: str, device: str | torch.device) -> str:
    """"fp32" or "bf16": `auto` decided for `device`, anything else as given."""
    if precision == "auto":
        return "bf16" if bf16_is_native(device) else "fp32"
    return precision


def autocast(precision: str, device: str | torch.device):
    """The context a training forward pass runs in: bf16 autocast for the matmuls (AMX on
    recent Intel CPUs; weights, optimiser and loss stay fp32) or nothing for fp32; `auto`
    picks one for the device (resolve_precision)."""
    if resolve_precision(precision, device) == "bf16":
        return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()

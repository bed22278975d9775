"""Shared bits of the benchmark scripts: machine description and markdown tables."""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
"""The repository: where the benchmarks run their commands."""


def machine() -> str:
    import numpy
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads), numpy {numpy.__version__}, "
            f"Python {platform.python_version()}")


def table(header: list[str], rows: list[list]) -> str:
    def fmt(v):
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def run_python(args: list[str], cwd: Path = ROOT) -> float:
    """Run `python ARGS` in the repository, or in the checkout `cwd` (echoed first, failing
    loudly); its wall seconds."""
    print("$", *([f"(cd {cwd})"] if cwd != ROOT else []), " ".join(args), flush=True)
    start = time.perf_counter()
    subprocess.run([sys.executable, *args], check=True, cwd=cwd)
    return time.perf_counter() - start


def show_defaults(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Append "(default: …)" to the help of every option that has a default and does not
    already name one, so `--help` shows the real defaults (options without help included)."""
    for action in parser._actions:
        help_text = action.help or ""
        if (not action.option_strings or action.help == argparse.SUPPRESS
                or action.default in (None, False, argparse.SUPPRESS)
                or "default" in help_text):
            continue
        action.help = f"{help_text.rstrip()} (default: %(default)s)".lstrip()
    return parser


def plot_curves(curves: dict[str, list], path: Path, title: str, views: str,
                reference: tuple[str, float, float] | None = None) -> None:
    """PSNR and SSIM against training wall time, one line per curve ([(seconds, iteration,
    PSNR, SSIM)]), side by side; `reference` (label, PSNR, SSIM) as dashed lines."""
    import matplotlib  # here: only the scripts that plot need it
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for label, curve in curves.items():
        seconds = [c[0] for c in curve]
        a.plot(seconds, [c[2] for c in curve], marker="o", label=label)
        b.plot(seconds, [c[3] for c in curve], marker="o", label=label)
    if reference is not None:
        name, psnr, ssim = reference
        a.axhline(psnr, color="grey", linestyle="--", label=f"{name} ({psnr:g})")
        b.axhline(ssim, color="grey", linestyle="--", label=f"{name} ({ssim:g})")
    a.set(xlabel="training wall time (s, 2 cores)", ylabel=f"PSNR (dB), {views}", title=title)
    b.set(xlabel="training wall time (s, 2 cores)", ylabel=f"SSIM, {views}")
    for axis in (a, b):
        axis.grid(alpha=0.3)
        axis.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")

"""`nerf-train demo` (what `make demo` runs): train → export → look at it, in a few minutes.

Fits the fast preset on the built-in procedural scene until its held-out PSNR reaches a
target (DEMO_TARGET_PSNR) or a time cap passes, whichever comes first, so a slow machine trains
longer instead of showing half a scene; it prints what it reached. Then it exports the model to
ONNX and opens the viewer when a display is available, or writes a turntable GIF (headless)
and says where it is.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

from export.format.errors import UserError, ensure_dir
from train.data import load_scene
from train.fit_scene import train_scene, write_scene_outputs
from train.presets import get_preset

DEMO_LR = 1e-2
DEMO_LR_DECAY = 1.0
DEMO_LR_WARMUP = 0
DEMO_NETWORK_LR = None
"""The demo trains grids and MLPs at one constant 1e-2 from the first step. The fast preset
warms up to its two rates and anneals them to 0.1× over the budget, which suits 5–15 minutes;
over the demo's 2 minutes annealing freezes the grids half-fitted (BENCHMARKS.md, "The demo's
2-minute budget"), and the demo's procedural scene (over black) does not need the warm-up that
guards white backgrounds. Its measured behaviour is with these values; the two rates were not
measured on it."""

DEMO_TARGET_PSNR = 27.0
"""Held-out PSNR at which the demo stops training: every object of the procedural scene is
there (23.5 dB still missed two of the four; BENCHMARKS.md's 2-minute run reached 28.9 dB)."""

DEMO_SECONDS = 600.0
"""The time cap: a machine too slow to reach the target by then shows what it has, and says so."""

DEMO_EVAL_EVERY = 100
"""Evaluate (and so test the target) every this many iterations (the preset's 500 would
overshoot the target by minutes on a 2-core machine)."""


def run_demo(out: Path, seconds: float = DEMO_SECONDS, size: int = 100,
             window: bool | None = None, frames: int = 36,
             target_psnr: float = DEMO_TARGET_PSNR) -> int:
    out = ensure_dir(out)
    scene = load_scene("procedural", size=size)
    preset = dataclasses.replace(get_preset("fast"), lr=DEMO_LR, lr_decay=DEMO_LR_DECAY,
                                 lr_warmup=DEMO_LR_WARMUP, network_lr=DEMO_NETWORK_LR,
                                 eval_every=DEMO_EVAL_EVERY,
                                 eval_share=None)  # each evaluation checks the target
    print(f"[1/3] training the fast preset (constant learning rate) on the procedural scene "
          f"({scene.n_views} views, {size}×{size}) until the held-out PSNR reaches "
          f"{target_psnr:g} dB, at most {seconds:.0f} s")
    result = train_scene(scene, preset, out_dir=out, time_budget=seconds,
                         target_psnr=target_psnr)
    write_scene_outputs(result, scene, None, out)
    if result.test_psnr >= target_psnr:
        print(f"      reached {result.test_psnr:.2f} dB held-out PSNR after {result.iteration} "
              f"iterations, {result.seconds:.0f} s -> {out / 'test_view.png'}")
    else:
        print(f"      held-out PSNR {result.test_psnr:.2f} dB after {result.iteration} iterations "
              f"when the {seconds:.0f} s cap ran out, below the {target_psnr:g} dB target: the "
              f"model may look incomplete (a longer --seconds trains on) "
              f"-> {out / 'test_view.png'}")

    model_path = out / "model.onnx"
    print(f"[2/3] exporting to {model_path}")
    # through nerf-export, as the viewer below: train/ imports no part of export/ but its
    # torch-free format folder (export/onnx_export.py is the one that imports train/)
    code = subprocess.call([sys.executable, "-m", "export", str(out / "checkpoint.pt"),
                            "-o", str(model_path)])
    if code != 0:
        raise UserError(f"the export failed (exit {code}); the checkpoint is at "
                        f"{out / 'checkpoint.pt'}")

    if window is None:
        window = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    viewer = [sys.executable, "-m", "viewer", str(model_path)]
    if window:
        print("[3/3] opening the viewer (drag to orbit, scroll to zoom, Esc to quit)")
        code = subprocess.call(viewer)
        if code == 0:
            return 0
        print("      the window could not open; writing a turntable instead")
    gif = out / "orbit.gif"
    print(f"[3/3] no display: rendering a {frames}-frame turntable headless")
    code = subprocess.call(viewer + ["--headless", "--turntable", str(frames), "--out", str(gif)])
    if code != 0:
        raise UserError(f"the headless viewer failed (exit {code}); the model is at {model_path}")
    print(f"\ndone: look at {gif} (and {out / 'test_view.png'}); open the model with\n"
          f"  nerf-view {model_path}")
    return 0

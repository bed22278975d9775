"""The window's latency as a person feels it: the first picture after a camera move starts, and
the refined (full-size) picture after it stops, in the real glfw window.

    xvfb-run -a -s "-screen 0 1920x1200x24" python bench/bench_window.py MODEL.onnx
    xvfb-run -a -s "-screen 0 1920x1200x24" python bench/bench_window.py MODEL.onnx \\
        --windows 400,640,800 --moves 5

Each window size opens `nerf-view MODEL` (the window's defaults: RenderSettings.for_window, a
baked or refined occupancy grid and early termination; the bake is cached beside the model, so
the first window may bake it), waits until the first full-size frame shows, then makes --moves
short drags (8 cursor steps, ~0.1 s each) through viewer.script (see `script`). From the
frames the window reports (viewer.app.AppStats: when each move began, when each frame reached
the screen and when the view it shows last changed):

- first picture: from a move's first view change to the first frame on screen that shows a
  view of that move (reduced while moving, sized by viewer.progressive to ~60 ms), for moves
  from a still picture and for moves that interrupt a refinement under way (a second run per
  window whose drags come INTERRUPT_AFTER s apart);
- refined: from the camera stopping (the move's last view change) to its full-size frame on
  screen (includes the window's SETTLE_SECONDS, 0.15 s, before a refinement starts, unless
  the moving frame is already the full size).

Prints a table (median and worst of --moves) with the moving frame's size. Needs a display:
under Xvfb the screen must be larger than the largest window (the -s option above).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import machine, show_defaults, table  # noqa: E402
from export.format.runtime import open_model  # noqa: E402


def script(width: int, height: int, moves: int, steps: int = 8,
           interrupt: bool = False) -> list[dict]:
    """Wait for the first full-size frame, then `moves` drags of `steps` cursor steps (one a
    UI-loop iteration, ~10 ms while a script runs). Each drag is followed by a wait for its
    refined frame and a pause longer than the window's settle time, or, with `interrupt`, by
    only INTERRUPT_AFTER seconds, so the next drag starts while that refinement is under way."""
    cx, cy = width / 2, height / 2
    plan: list[dict] = [{"wait": "idle"}, {"sleep": 0.3}]
    for i in range(moves):
        dx = 40 if i % 2 == 0 else -40
        plan.append({"drag": [cx, cy, cx + dx, cy + 10], "steps": steps})
        if interrupt and i + 1 < moves:
            plan.append({"sleep": INTERRUPT_AFTER})
        else:
            plan += [{"wait": "idle"}, {"sleep": 0.3}]
    return plan + [{"quit": True}]


INTERRUPT_AFTER = 0.3
"""Seconds from one drag's end to the next one's start in the interrupting runs: past the
window's SETTLE_SECONDS (0.15 s), so the refinement has started."""


@dataclass
class Move:
    start: float  # its first view change (perf_counter)
    first: float  # seconds to the first frame on screen that shows a view of this move
    first_size: tuple[int, int]
    first_samples: int  # a ray's in that frame (the window's moving frames: RenderSettings)
    refined: float | None  # camera stop to its full-size frame on screen (None: interrupted)
    interrupting: bool  # the previous view's full-size frame was not on screen yet


def moves_of(stats) -> list[Move]:
    """Each camera move after the first full-size frame, from what the window reports."""
    timeline = stats.timeline
    first_full = next(f.shown_at for f in timeline if f.full)
    starts = [t for t in stats.moves if t > first_full]
    moves, previous_done = [], first_full
    for i, start in enumerate(starts):
        end = starts[i + 1] if i + 1 < len(starts) else float("inf")
        frames = [f for f in timeline if start <= f.view_at < end]
        if not frames:
            continue
        full = [f for f in frames if f.full]
        moves.append(Move(start, frames[0].shown_at - start, frames[0].size, frames[0].samples,
                          full[-1].shown_at - full[-1].view_at if full else None,
                          previous_done is None or previous_done > start))
        previous_done = full[-1].shown_at if full else None
    return moves


def _ms(values: list[float]) -> tuple[str, str]:
    if not values:
        return "—", "—"
    return f"{1e3 * statistics.median(values):.0f}", f"{1e3 * max(values):.0f}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path, help="model.onnx written by nerf-export")
    p.add_argument("--windows", default="400,640,800", help="square window sizes")
    p.add_argument("--moves", type=int, default=5, help="camera moves per window size")
    p.add_argument("--threads", type=int, default=None,
                   help="onnxruntime threads (default: nerf-view's)")
    p.add_argument("--int8", action="store_true", help="as nerf-view --int8")
    p.add_argument("--samples", type=int, default=None,
                   help="samples per ray (default: the model's), as nerf-view --samples")
    p.add_argument("--moving-samples", type=int, default=None,
                   help="while moving (default: the window's), as nerf-view --moving-samples")
    args = show_defaults(p).parse_args()
    if not os.environ.get("DISPLAY"):
        p.error("no DISPLAY: run under xvfb-run (see the usage above)")
    if not args.model.is_file():
        p.error(f"{args.model}: no such file")

    from viewer.app import AppOptions, run_app  # glfw: only once a display is known
    from viewer.pipeline import RenderSettings

    print(machine())
    print(f"model: {args.model}" + (" (int8)" if args.int8 else ""))
    rows = []
    for side in (int(s) for s in args.windows.split(",")):
        moves = []
        for interrupt in (False, True):
            model = open_model(args.model, threads=args.threads,
                               precision="int8" if args.int8 else "fp32")
            render = RenderSettings.for_window(samples=args.samples,
                                               moving_samples=args.moving_samples)
            stats = run_app(model, AppOptions(width=side, height=side, render=render),
                            script(side, side, args.moves, interrupt=interrupt))
            full = next(f.size for f in stats.timeline if f.full)
            if full != (side, side):
                print(f"the window is {full[0]}×{full[1]}, not {side}×{side}: is the X screen "
                      "large enough?", file=sys.stderr)
                return 1
            moves += moves_of(stats)
        still = [m.first for m in moves if not m.interrupting]
        interrupting = [m.first for m in moves if m.interrupting]
        refined = [m.refined for m in moves if m.refined is not None]
        if not still or not interrupting or not refined:
            print(f"{side}²: a kind of move was not measured ({len(still)} from still, "
                  f"{len(interrupting)} interrupting, {len(refined)} refined)", file=sys.stderr)
            return 1
        size = statistics.median(m.first_size[0] for m in moves)
        samples = statistics.median(m.first_samples for m in moves)
        rows.append([f"{side}²", f"{len(still)} + {len(interrupting)}",
                     f"{size:.0f}², {samples:.0f} spp",
                     *_ms(still), *_ms(interrupting), *_ms(refined)])
    print(table(["window", "moves (still + interrupting)", "first frame",
                 "first picture ms, from still (median)", "(worst)",
                 "first picture ms, interrupting a refinement (median)", "(worst)",
                 "refined ms (median)", "(worst)"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The window's latency as a person feels it: the first picture after a camera move starts, and
the refined (full-size) picture after it stops, in the real glfw window.

    xvfb-run -a -s "-screen 0 1920x1200x24" python bench/bench_window.py MODEL.onnx
    xvfb-run -a -s "-screen 0 1920x1200x24" python bench/bench_window.py MODEL.onnx \\
        --windows 400,640,800 --moves 5

Each window size opens `nerf-view MODEL` (the window's defaults: RenderSettings.for_window, a
baked or refined occupancy grid and early termination; the bake is cached beside the model, so
the first window may bake it), waits until the first full-size frame shows, then makes --moves
short drags (8 cursor steps, ~0.1 s each) through viewer.script, each followed by a wait for
the refined frame. From the frames the window reports (viewer.app.AppStats: when each move
began, when each frame reached the screen and when the view it shows last changed):

- first picture: from a move's first view change to the first frame on screen that shows a
  view of that move (reduced while moving, sized by viewer.progressive to ~80 ms);
- refined: from the camera stopping (the move's last view change) to its full-size frame on
  screen (includes the window's SETTLE_SECONDS, 0.15 s, before the refinement starts).

Prints a table (median and worst of --moves) with the moving frame's size. Needs a display:
under Xvfb the screen must be larger than the largest window (the -s option above).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import machine, show_defaults, table  # noqa: E402
from export.format.runtime import open_model  # noqa: E402


def script(width: int, height: int, moves: int, steps: int = 8) -> list[dict]:
    """Wait for the first full-size frame, then `moves` drags of `steps` cursor steps (one a
    UI-loop iteration, ~10 ms while a script runs), each followed by a wait for the refined
    frame and a pause longer than the window's settle time (so each drag is its own move)."""
    cx, cy = width / 2, height / 2
    script: list[dict] = [{"wait": "idle"}, {"sleep": 0.3}]
    for i in range(moves):
        dx = 40 if i % 2 == 0 else -40
        script += [{"drag": [cx, cy, cx + dx, cy + 10], "steps": steps}, {"wait": "idle"},
                   {"sleep": 0.3}]
    return script + [{"quit": True}]


def latencies(stats) -> tuple[list[float], list[float], list[tuple[int, int]]]:
    """(first-picture seconds, refined seconds, moving frame sizes), one entry per move after
    the first full-size frame."""
    timeline = stats.timeline
    first_full = next(f.shown_at for f in timeline if f.full)
    first, refined, sizes = [], [], []
    moves = [t for t in stats.moves if t > first_full]
    for i, start in enumerate(moves):
        end = moves[i + 1] if i + 1 < len(moves) else float("inf")
        frames = [f for f in timeline if start <= f.view_at < end]
        if not frames:
            continue
        first.append(frames[0].shown_at - start)
        sizes.append(frames[0].size)
        last = [f for f in frames if f.full]
        if last:
            refined.append(last[-1].shown_at - last[-1].view_at)
    return first, refined, sizes


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path, help="model.onnx written by nerf-export")
    p.add_argument("--windows", default="400,640,800", help="square window sizes")
    p.add_argument("--moves", type=int, default=5, help="camera moves per window size")
    p.add_argument("--threads", type=int, default=None,
                   help="onnxruntime threads (default: nerf-view's)")
    p.add_argument("--int8", action="store_true", help="as nerf-view --int8")
    args = show_defaults(p).parse_args()
    if not os.environ.get("DISPLAY"):
        p.error("no DISPLAY: run under xvfb-run (see the usage above)")
    if not args.model.is_file():
        p.error(f"{args.model}: no such file")

    from viewer.app import AppOptions, run_app  # glfw: only once a display is known

    print(machine())
    print(f"model: {args.model}" + (" (int8)" if args.int8 else ""))
    rows = []
    for side in (int(s) for s in args.windows.split(",")):
        model = open_model(args.model, threads=args.threads,
                           precision="int8" if args.int8 else "fp32")
        stats = run_app(model, AppOptions(width=side, height=side),
                        script(side, side, args.moves))
        full = next(f.size for f in stats.timeline if f.full)
        if full != (side, side):
            print(f"the window is {full[0]}×{full[1]}, not {side}×{side}: is the X screen "
                  "large enough?", file=sys.stderr)
            return 1
        first, refined, sizes = latencies(stats)
        if not first or not refined:
            print(f"{side}²: no move measured (title: {stats.title})", file=sys.stderr)
            return 1
        size = statistics.median(w for w, _ in sizes)
        rows.append([f"{side}²", len(first), f"{size:.0f}²",
                     f"{1e3 * statistics.median(first):.0f}", f"{1e3 * max(first):.0f}",
                     f"{1e3 * statistics.median(refined):.0f}", f"{1e3 * max(refined):.0f}"])
    print(table(["window", "moves", "moving frame", "first picture ms (median)",
                 "first picture ms (worst)", "refined ms (median)", "refined ms (worst)"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

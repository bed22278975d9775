"""What building a trained field's atlases costs (issue 26: an evaluation's fixed cost, paid by
every evaluation of a run and by `nerf-train eval`): `pair_atlas(tile_grid(grid))` (the tiles,
their padding and the halves' concatenation: three copies, what `FastField` built until
session 28 and what the exported graph still does) against `build_atlas` (one zeroed atlas,
each row of tiles copied in once), level by level on the grids of a fast model of a scene,
then the held-out evaluation of a progress curve (one view, its ~16 k pixels) with each, and
every level's first build in a fresh process (where its memory is touched for the first time:
a run's first evaluation, `nerf-train eval`).

    python bench/bench_atlas.py                       # fern images_8, the forward model
    python bench/bench_atlas.py --data procedural     # the built-in object scene
    python bench/bench_atlas.py --repeats 5

The two alternate, --repeats rounds (these machines drift: compare within one run). The
grids are an untrained model's (their values do not change the copies' cost); the
evaluation of an untrained model scores every sample (its occupancy grid is full).
"""

from __future__ import annotations

import argparse
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import machine, show_defaults, table  # noqa: E402
from export.format.atlas import atlas_shape  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "fern"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(DATA), help="an LLFF folder, any scene, or procedural")
    p.add_argument("--downscale", type=int, default=8, help="its images_N (LLFF folders)")
    p.add_argument("--repeats", type=int, default=3, help="rounds of each way")
    p.add_argument("--first-in-process", choices=("before", "now"), default=None,
                   help=argparse.SUPPRESS)  # (the fresh-process measurement, one way, inside)
    args = show_defaults(p).parse_args()
    if args.data != "procedural" and not Path(args.data).exists():
        print(f"{args.data}: not found (pass --data)", file=sys.stderr)
        return 2

    import train.fast as fast
    from train.atlas import build_atlas, pair_atlas, tile_grid
    from train.data import load_scene
    from train.fit_scene import _start
    from train.presets import for_scene_model, get_preset

    llff = Path(args.data, "poses_bounds.npy").exists()
    scene = load_scene(args.data, split="train", downscale=args.downscale if llff else None)
    kind = scene.scene_model.kind if scene.scene_model is not None else "object"
    preset, _ = for_scene_model(get_preset("fast"), kind)
    run = _start(scene, preset, None, None, torch.device("cpu"), None, False)
    grids = [g.detach().contiguous() for g in run.state.model.grid_views()]  # [1, C, D, H, W]
    ways = {"pair_atlas(tile_grid) (before)": lambda g: pair_atlas(tile_grid(g), g.shape[-2]),
            "build_atlas (now)": build_atlas}
    if args.first_in_process is not None:  # memory the process has not touched yet
        way = list(ways.values())[0 if args.first_in_process == "before" else 1]
        start = time.perf_counter()
        atlases = [way(grid) for grid in grids]
        print(time.perf_counter() - start)
        return 0 if atlases else 1

    times = {(level, name): [] for level in range(len(grids)) for name in ways}
    for _ in range(args.repeats):
        for name, way in ways.items():
            for level, grid in enumerate(grids):
                start = time.perf_counter()
                atlas = way(grid)
                times[level, name].append(time.perf_counter() - start)
                del atlas
    rows = []
    for level, grid in enumerate(grids):
        before, now = (statistics.median(times[level, name]) for name in ways)
        D, H, W = grid.shape[-3:]
        atlas_mb = math.prod(atlas_shape((D, H, W), grid.shape[1])) * 4 / 2**20
        rows.append([level, f"{W}×{H}×{D}", round(atlas_mb, 1), round(1e3 * before, 1),
                     round(1e3 * now, 1), round(before / now, 2)])
    total = [sum(statistics.median(times[level, name]) for level in range(len(grids)))
             for name in ways]
    rows.append(["all", "", "", round(1e3 * total[0], 1), round(1e3 * total[1], 1),
                 round(total[0] / total[1], 2)])

    # the progress curve's evaluation with each (FastField._atlases builds them once for it)
    current = fast.build_atlas
    evaluation = {name: [] for name in ways}
    try:
        for _ in range(args.repeats):
            for name, way in ways.items():
                fast.build_atlas = way
                run.state.model._atlas_cache = None
                start = time.perf_counter()
                run.evaluate(stride=None)
                evaluation[name].append(time.perf_counter() - start)
    finally:
        fast.build_atlas = current
    before, now = (statistics.median(evaluation[name]) for name in ways)
    rows.append(["a progress evaluation", "", "", round(1e3 * before, 1), round(1e3 * now, 1),
                 round(before / now, 2)])

    # every level's first build in a fresh process (the run's first evaluation, nerf-train eval):
    # its memory is page-faulted in for the first time
    fresh = {"before": [], "now": []}
    for _ in range(args.repeats):
        for way in fresh:
            done = subprocess.run([sys.executable, __file__, "--data", args.data, "--downscale",
                                   str(args.downscale), "--first-in-process", way],
                                  check=True, capture_output=True, text=True)
            fresh[way].append(float(done.stdout.split()[-1]))
    before, now = (statistics.median(fresh[way]) for way in fresh)
    rows.append(["all, first in a process", "", "", round(1e3 * before, 1), round(1e3 * now, 1),
                 round(before / now, 2)])

    print(f"{scene.name}: {scene.W}×{scene.H}, {kind}, {len(grids)} levels; {machine()}")
    print(table(["level", "grid (x×y×z)", "atlas MB", "before ms (median)", "now ms",
                 "speed-up"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

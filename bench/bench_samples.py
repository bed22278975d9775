"""Where a fast model's frame spends its samples (issue 16): of the samples its occupancy grid
lets through (what the exact viewer path evaluates), how many carry weight.

    python bench/bench_samples.py bench/out/large_400_900s/checkpoint.pt --size 400

Renders the first training pose at --size × --size with `train.fast.render_rays` (the torch
reference), counts the occupied samples per ray and the share whose compositing weight
T·α exceeds each threshold. Samples below 1e-8 add nothing to the picture: they sit in
occupied cells in front of the surface or behind it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import show_defaults, table  # noqa: E402
from train.checkpoint import build_model, load_checkpoint, scene_render_config  # noqa: E402
from train.fast import render_rays  # noqa: E402
from train.rays import get_rays  # noqa: E402
from train.sampling import stratified_sampling  # noqa: E402

THRESHOLDS = (1e-8, 1e-6, 1e-5, 1e-4, 1e-3)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="a fast-preset checkpoint.pt")
    p.add_argument("--size", type=int, default=400, help="square frame size (default: 400)")
    args = show_defaults(p).parse_args()
    payload = load_checkpoint(args.checkpoint)
    model = build_model(payload, args.checkpoint).eval()
    config = scene_render_config(payload, args.checkpoint)
    S = args.size
    K = torch.tensor(config["intrinsics"], dtype=torch.float32)
    K[:2, :2] *= S / config["width"]
    K[0, 2] = K[1, 2] = (S - 1) / 2
    origins, directions = get_rays(S, S, K, torch.tensor(config["poses"][0], dtype=torch.float32))
    near, far, n = config["near"], config["far"], config["n_samples"]
    weights, occupied = [], []
    with torch.no_grad():
        for o, d in zip(origins.reshape(-1, 3).split(4096), directions.reshape(-1, 3).split(4096)):
            weights.append(render_rays(model, o, d, near, far, n).weights)
            occupied.append(model.occupied(stratified_sampling(o, d, near, far, n)[0]))
    weights, occupied = torch.cat(weights), torch.cat(occupied)
    evaluated = weights[occupied]
    print(f"{args.checkpoint}: {S}×{S}, first training pose, {n} samples per ray")
    print(f"occupied samples {evaluated.numel()} ({evaluated.numel() / S**2:.2f} per ray; "
          f"{occupied.any(1).float().mean():.1%} of the rays have any)")
    print(table(["weight above", "share of the occupied samples"],
                [[f"{t:g}", f"{(evaluated > t).float().mean():.3f}"] for t in THRESHOLDS]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Where a fast model's frame spends its samples (issue 16): of the samples its occupancy grid
lets through (what the exact viewer path evaluates), how many carry weight.

    python bench/bench_samples.py bench/out/large_400_900s/checkpoint.pt --size 400
    python bench/bench_samples.py bench/out/llff_fern_8_900s_s15/checkpoint.pt   # its own size

Renders the first training pose at --size × --size (default: the training views' own size
and camera) with `train.fast.render_rays` (the torch reference, through the model's scene
model: NDC or contraction), counts the occupied samples per ray and the share whose
compositing weight T·α exceeds each threshold, and the share that still sees a
transmittance T above it (the rest lie behind the surface: only early termination, which
the exact frame does not do, would skip them). Samples below 1e-8 add nothing to the
picture: they sit in occupied cells in front of the surface or behind it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import show_defaults, table  # noqa: E402
from export.format.scene_model import SceneModel  # noqa: E402
from train.checkpoint import build_model, load_checkpoint, scene_render_config  # noqa: E402
from train.fast import render_rays  # noqa: E402
from train.rays import get_rays  # noqa: E402
from train.scene_model import sample_along_rays, warp_rays  # noqa: E402

THRESHOLDS = (1e-8, 1e-6, 1e-5, 1e-4, 1e-3)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="a fast-preset checkpoint.pt")
    p.add_argument("--size", type=int, default=None,
                   help="square frame size (default: the training views' width × height)")
    args = show_defaults(p).parse_args()
    payload = load_checkpoint(args.checkpoint)
    model = build_model(payload, args.checkpoint).eval()
    config = scene_render_config(payload, args.checkpoint)
    K = torch.tensor(config["intrinsics"], dtype=torch.float32)
    W, H = config["width"], config["height"]
    if args.size is not None:
        K[:2, :2] *= args.size / W
        K[0, 2] = K[1, 2] = (args.size - 1) / 2
        W = H = args.size
    scene_model = SceneModel.from_dict(config["scene_model"], args.checkpoint)
    origins, directions = get_rays(H, W, K, torch.tensor(config["poses"][0], dtype=torch.float32))
    origins, directions, seen = warp_rays(scene_model, origins.reshape(-1, 3),
                                          directions.reshape(-1, 3))
    near, far, n = config["near"], config["far"], config["n_samples"]
    weights, transmittance, occupied = [], [], []
    with torch.no_grad():
        for o, d, v in zip(origins.split(4096), directions.split(4096), seen.split(4096)):
            result = render_rays(model, o, d, near, far, n, view_directions=v,
                                 scene_model=scene_model)
            weights.append(result.weights)
            transmittance.append(result.transmittance)
            occupied.append(model.occupied(sample_along_rays(scene_model, o, d, near, far, n)[0]))
    weights, transmittance, occupied = torch.cat(weights), torch.cat(transmittance), \
        torch.cat(occupied)
    evaluated, seen_through = weights[occupied], transmittance[occupied]
    print(f"{args.checkpoint}: {W}×{H}, first training pose, {n} samples per ray")
    print(f"occupied samples {evaluated.numel()} ({evaluated.numel() / (W * H):.2f} per ray; "
          f"{occupied.any(1).float().mean():.1%} of the rays have any)")
    print(table(["above", "share with weight T·α above", "share with transmittance T above"],
                [[f"{t:g}", f"{(evaluated > t).float().mean():.3f}",
                  f"{(seen_through > t).float().mean():.3f}"] for t in THRESHOLDS]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

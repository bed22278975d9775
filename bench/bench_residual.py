"""Where a model's error lies (issue 26: what would close fern's gap): for every view a
`nerf-train eval` scored, the PSNR of its render against the image, then after blurring both
by a Gaussian of σ pixels (what is left is the error coarser than σ), the mean colour
offset, and the PSNR after the best affine colour map of each render onto its image (3×3 +
bias, least squares: the most a per-image exposure / white-balance code could take away).

    nerf-train eval RUN/checkpoint.pt DATA --split train --out RUN/eval_train
    python bench/bench_residual.py RUN/eval_test RUN/eval_train --figure residual.jpg

Each folder is an eval's --out (renders/<view>.png, cameras.npz with the images, and
metrics.json). High PSNR after a 1 px blur means the error is fine detail the field does
not resolve; a low one, misplaced geometry or colour; a large mean offset, exposure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import show_defaults, table  # noqa: E402
from export.format.conventions import psnr  # noqa: E402


def blurred(image: np.ndarray, sigma: float) -> np.ndarray:
    """image [H, W, C] convolved with a Gaussian of `sigma` px along H and W (edges
    repeated), separably."""
    if sigma <= 0:
        return image
    radius = int(np.ceil(3 * sigma))
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    taps /= taps.sum()
    out = image
    for axis in (0, 1):
        padded = np.pad(out, [(radius, radius) if a == axis else (0, 0)
                              for a in range(out.ndim)], mode="edge")
        out = sum(w * np.take(padded, np.arange(k, k + out.shape[axis]), axis=axis)
                  for k, w in enumerate(taps))
    return out


def colour_mapped(render: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The render through the affine colour map (3×3 + bias) that brings it closest to the
    image in the least-squares sense."""
    a = np.concatenate((render.reshape(-1, 3), np.ones((render[..., 0].size, 1))), axis=1)
    m, *_ = np.linalg.lstsq(a, truth.reshape(-1, 3), rcond=None)
    return (a @ m).reshape(render.shape)


def residuals(folder: Path, sigmas: list[float]) -> list[dict]:
    """Per view of an eval folder: name, PSNR at each σ (0 = as scored), mean offset, PSNR
    after the best affine colour map."""
    metrics = json.loads((folder / "metrics.json").read_text())
    images = np.load(folder / "cameras.npz")["images"]
    from PIL import Image
    rows = []
    for view, truth in zip(metrics["per_view"], images):
        render = np.asarray(Image.open(folder / "renders" / f"{view['name']}.png")
                            .convert("RGB"), dtype=np.float64) / 255.0
        truth = np.clip(truth[..., :3].astype(np.float64), 0.0, 1.0)
        rows.append({"name": view["name"], "split": metrics.get("split", "?"),
                     "psnr": [psnr(blurred(render, s), blurred(truth, s)) for s in sigmas],
                     "offset": (render - truth).reshape(-1, 3).mean(0),
                     "mapped": psnr(colour_mapped(render, truth), truth)})
    return rows


def sheet(folder: Path, path: Path, amplify: float = 4.0) -> None:
    """The first view of the folder: its image, the render, |render − image| × amplify."""
    from PIL import Image, ImageDraw
    metrics = json.loads((folder / "metrics.json").read_text())
    view = metrics["per_view"][0]
    truth = np.clip(np.load(folder / "cameras.npz")["images"][0][..., :3], 0, 1) * 255
    render = np.asarray(Image.open(folder / "renders" / f"{view['name']}.png").convert("RGB"),
                        dtype=np.float64)
    error = np.clip(np.abs(render - truth).mean(-1, keepdims=True) * amplify, 0, 255)
    tiles = [truth, render, np.repeat(error, 3, axis=-1)]
    labels = [f"{view['name']} ({metrics.get('split', '?')})",
              f"render, {view['psnr']:.2f} dB", f"|render - image| x {amplify:g}"]
    band, width = 24, truth.shape[1]
    out = Image.new("RGB", (3 * width, band + truth.shape[0]), "white")
    draw = ImageDraw.Draw(out)
    for k, (tile, label) in enumerate(zip(tiles, labels)):
        out.paste(Image.fromarray(tile.astype(np.uint8)), (k * width, band))
        draw.text((k * width + 6, 6), label, fill="black")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    out.save(tmp, quality=90)
    tmp.replace(path)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", type=Path, nargs="+", help="`nerf-train eval --out` folders")
    p.add_argument("--sigmas", default="1,2,4", help="blur radii in pixels, comma-separated")
    p.add_argument("--per-view", action="store_true", help="a row per view, not per folder")
    p.add_argument("--figure", type=Path, default=None,
                   help="write the first folder's first view, its render and error here")
    args = show_defaults(p).parse_args()
    sigmas = [0.0] + [float(s) for s in args.sigmas.split(",") if s]
    for folder in args.folders:
        missing = [n for n in ("metrics.json", "cameras.npz", "renders") if
                   not (folder / n).exists()]
        if missing:
            print(f"{folder}: not a `nerf-train eval --out` folder (no {missing[0]})",
                  file=sys.stderr)
            return 2
    header = ["folder", "split", "views", "PSNR"] + [f"blur σ {s:g} px" for s in sigmas[1:]] \
        + ["mean offset (r, g, b)", "best colour map"]
    rows = []
    for folder in args.folders:
        views = residuals(folder, sigmas)
        groups = [[v] for v in views] if args.per_view else [views]
        for group in groups:
            label = group[0]["name"] if args.per_view else folder.name
            rows.append([label, group[0]["split"], len(group)]
                        + [round(float(np.mean([v["psnr"][k] for v in group])), 2)
                           for k in range(len(sigmas))]
                        + [" ".join(f"{c:+.4f}" for c in np.mean([v["offset"] for v in group],
                                                                  axis=0))]
                        + [round(float(np.mean([v["mapped"] for v in group])), 2)])
    print(table(header, rows))
    if args.figure is not None:
        sheet(args.folders[0], args.figure)
        print(f"-> {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

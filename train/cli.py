"""`nerf-train`: fit an image or a scene, render a checkpoint, write the procedural scene."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from export.files import OneLineArgumentParser, UserError, cli_entry, ensure_dir


def _positive_int(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
        return value

    return parse


def _non_negative_int(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
        return value

    return parse


def _int_list(name: str):
    def parse(text: str) -> list[int]:
        try:
            values = [int(v) for v in text.split(",") if v.strip() != ""]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be comma-separated integers, got {text!r}") from None
        if not values:
            raise argparse.ArgumentTypeError("is empty")
        return values

    return parse


def _resolve_device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise UserError(f"--device must be auto, cpu or cuda[:N], got {device!r}")
    return device


# ---------------------------------------------------------------------------- image


def _add_image_parser(sub) -> None:
    p = sub.add_parser(
        "image", help="fit a 2D image with a positional-encoding MLP (handout part 1)",
        description="Fit an MLP from normalised pixel coordinates to RGB (Adam + MSE). "
        "Writes reconstruction.png, psnr.png, comparison.png, checkpoint.pt and metrics.json.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("image", type=Path, help="target image (PNG, JPEG or any Pillow format)")
    p.add_argument("--frequencies", "-L", type=_non_negative_int("--frequencies"), default=6,
                   help="positional-encoding frequencies L (0 = no encoding)")
    p.add_argument("--iterations", type=_positive_int("--iterations"), default=10_000)
    p.add_argument("--lr", type=float, default=5e-4, help="Adam learning rate")
    p.add_argument("--filter-size", type=_positive_int("--filter-size"), default=128,
                   help="width of the two hidden layers")
    p.add_argument("--seed", type=int, default=5670)
    p.add_argument("--max-side", type=_positive_int("--max-side"), default=None,
                   help="downscale (box filter) so the longer side is N pixels")
    p.add_argument("--precision", choices=("fp32", "bf16"), default="bf16",
                   help="training matmul precision (bf16 autocast uses AMX; PSNR is fp32)")
    p.add_argument("--out", type=Path, default=Path("runs/image"), help="output folder")
    p.add_argument("--device", default="cpu", help="cpu, cuda[:N] or auto")
    p.add_argument("--compare", type=_int_list("--compare"), default=None, metavar="L,L,...",
                   help="fit each L (e.g. 0,2,6) and write a side-by-side comparison figure")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_image)


def _run_image(args) -> int:
    from train.fit_image import ImageFitConfig, fit_image, write_image_outputs
    from train.images import load_image
    from train.io import write_json
    from train.plots import side_by_side

    if not args.lr > 0:
        raise UserError(f"--lr must be > 0, got {args.lr}")
    levels = args.compare if args.compare is not None else [args.frequencies]
    if any(level < 0 for level in levels):
        raise UserError(f"--compare: frequencies must be >= 0, got {levels}")
    device = _resolve_device(args.device)
    target = load_image(args.image, max_side=args.max_side)  # validates before any output
    out = ensure_dir(args.out)
    H, W = target.shape[:2]
    print(f"{args.image}: {W}×{H} pixels, {args.iterations} iterations, "
          f"L ∈ {levels}, {args.precision} on {device}")

    results = {}
    for level in levels:
        config = ImageFitConfig(
            num_frequencies=level, filter_size=args.filter_size, iterations=args.iterations,
            lr=args.lr, seed=args.seed, device=device, precision=args.precision,
        )
        result = fit_image(target, config, progress=not args.quiet, desc=f"L={level}")
        run_dir = ensure_dir(out / f"L{level}") if args.compare is not None else out
        write_image_outputs(result, target, config, run_dir)
        results[level] = result
        print(f"L={level}: PSNR {result.psnr:.2f} dB in {result.seconds:.1f} s "
              f"({1000 * result.seconds / args.iterations:.1f} ms/iteration) -> {run_dir}")

    if args.compare is not None:
        side_by_side(
            [("target", target)]
            + [(f"L={lv}: {r.psnr:.2f} dB", r.reconstruction) for lv, r in results.items()],
            out / "comparison.png",
            curves={f"L={lv}": r.curve for lv, r in results.items()},
        )
        write_json(out / "comparison.json", {
            f"L{lv}": {"psnr": r.psnr, "seconds": r.seconds} for lv, r in results.items()})
        print(f"comparison figure: {out / 'comparison.png'}")
    return 0


# ---------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="nerf-train",
        description="Train neural fields: fit a 2D image or a 3D scene (NeRF).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_image_parser(sub)
    for hook in _EXTRA_COMMANDS:
        hook(sub)
    return parser


# later stages register their sub-commands here (scene, render, make-scene)
_EXTRA_COMMANDS: list = []


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except ValueError as error:  # config validation: a one-line message naming the option
        raise UserError(str(error)) from None


if __name__ == "__main__":
    sys.exit(main())

"""`nerf-train`: fit an image or a scene, render a checkpoint, write the procedural scene."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from export.files import OneLineArgumentParser, UserError, cli_entry, ensure_dir


def _int_at_least(minimum: int):
    """argparse type: an integer >= minimum (argparse prefixes the option's name)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def _positive_int(name: str):
    return _int_at_least(1)


def _non_negative_int(name: str):
    return _int_at_least(0)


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


# ---------------------------------------------------------------------------- scene


def _add_scene_parser(sub) -> None:
    from train.presets import PRESETS

    p = sub.add_parser(
        "scene", help="train a NeRF on a scene (handout part 2)",
        description="Train a NeRF. DATA is a course-format .npz, a tiny_nerf .npz, a Blender "
        "folder (transforms_train.json + PNGs) or 'procedural' (the built-in scene). Writes "
        "checkpoint.pt, psnr.png, test_view.png and metrics.json to --out.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("data", help="scene .npz, Blender folder, or 'procedural'")
    p.add_argument("--preset", default="course", choices=sorted(PRESETS),
                   help="training recipe; options below override its fields")
    p.add_argument("--iterations", type=_positive_int("--iterations"))
    p.add_argument("--lr", type=float)
    p.add_argument("--samples", type=_positive_int("--samples"), help="samples per ray")
    p.add_argument("--near", type=float)
    p.add_argument("--far", type=float)
    p.add_argument("--rays-per-batch", type=_positive_int("--rays-per-batch"),
                   help="random rays across all images per step (default: one whole image)")
    p.add_argument("--eval-every", type=_positive_int("--eval-every"))
    p.add_argument("--precision", choices=("fp32", "bf16"))
    p.add_argument("--chunk", type=_positive_int("--chunk"), help="samples per network call")
    p.add_argument("--width", type=_positive_int("--width"),
                   help="MLP width (course: 256; fast: its 64-wide density and colour MLPs)")
    p.add_argument("--background-opacity", type=float, metavar="W",
                   help="fast preset: L1 weight on the opacity of background pixels' rays "
                        "(0 = off)")
    p.add_argument("--pixel-jitter", action=argparse.BooleanOptionalAction, default=None,
                   help="fast preset: train on rays through random points of their pixels "
                        "(off: on lego_100 it cost ~2 dB, see BENCHMARKS.md)")
    p.add_argument("--tv-weight", type=float, metavar="W",
                   help="fast preset: weight of the total-variation penalty on its feature "
                        "grids (0 = off)")
    p.add_argument("--seed", type=int)
    p.add_argument("--perturb", action=argparse.BooleanOptionalAction, default=None,
                   help="jitter samples inside their bins while training")
    p.add_argument("--holdout", type=_int_list("--holdout"), metavar="I,J,...",
                   help="held-out test views (default: 5 spread views)")
    p.add_argument("--size", type=_positive_int("--size"), help="load images at this width")
    p.add_argument("--background", default="black", choices=("black", "white"),
                   help="composite RGBA inputs over this colour")
    p.add_argument("--scale", type=float, help="scale camera translations (Blender: 1/3)")
    p.add_argument("--time-budget", type=float, metavar="SECONDS",
                   help="stop after this much wall time (evaluation included)")
    p.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.pt")
    p.add_argument("--plot-poses", action="store_true", help="also write poses.png")
    p.add_argument("--out", type=Path, default=Path("runs/scene"))
    p.add_argument("--device", default="auto", help="auto, cpu or cuda[:N]")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=_run_scene)


def _run_scene(args) -> int:
    import dataclasses as dc

    from train.data import load_scene, split_views
    from train.fit_scene import train_scene, write_scene_outputs
    from train.presets import get_preset

    preset = get_preset(args.preset)
    model = preset.model
    if args.width:
        field = "hidden" if hasattr(model, "hidden") else "width"
        model = dc.replace(model, **{field: args.width})
    for option, value in (("--background-opacity", args.background_opacity),
                          ("--tv-weight", args.tv_weight)):
        if value is not None and not value >= 0:
            raise UserError(f"{option} must be >= 0, got {value}")
    preset = preset.replace(
        background_opacity=args.background_opacity, tv_weight=args.tv_weight,
        pixel_jitter=args.pixel_jitter,
        iterations=args.iterations, lr=args.lr, n_samples=args.samples, near=args.near,
        far=args.far, rays_per_batch=args.rays_per_batch, eval_every=args.eval_every,
        precision=args.precision, chunk=args.chunk, seed=args.seed, perturb=args.perturb,
        model=model,
    )
    preset.validate()
    if args.time_budget is not None and not args.time_budget > 0:
        raise UserError(f"--time-budget must be > 0 seconds, got {args.time_budget}")
    device = _resolve_device(args.device)
    scene = load_scene(args.data, size=args.size, background=args.background, scale=args.scale)
    split_views(scene.n_views, args.holdout)  # validate --holdout before writing anything
    resume = None
    if args.resume:
        resume = args.out / "checkpoint.pt"
        if not resume.is_file():
            raise UserError(f"--resume: {resume} does not exist")
    out = ensure_dir(args.out)
    print(f"{scene.name}: {scene.n_views} views at {scene.W}×{scene.H}, preset {preset.name}, "
          f"{preset.iterations} iterations, {preset.n_samples} samples, {preset.precision} "
          f"on {device}")
    result = train_scene(scene, preset, out_dir=out, holdout=args.holdout, device=device,
                         resume=resume, time_budget=args.time_budget, progress=not args.quiet)
    write_scene_outputs(result, scene, args.holdout, out, plot_poses=args.plot_poses)
    views = ", ".join(f"{p:.2f}" for p in result.per_view)
    print(f"held-out PSNR {result.test_psnr:.2f} dB (views: {views}) after {result.iteration} "
          f"iterations, {result.seconds:.0f} s -> {out}")
    return 0


def _add_render_parser(sub) -> None:
    p = sub.add_parser(
        "render", help="render poses with a trained checkpoint (torch reference)",
        description="Render every pose of a course-format .npz with torch one_forward_pass; "
        "saves float32 images, depth and opacity. Prints PSNR per view when FILE has images.",
    )
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--poses", type=Path, required=True, help="course-format .npz (poses)")
    p.add_argument("--out", type=Path, required=True, help="output .npz")
    p.add_argument("--chunk", type=_positive_int("--chunk"), default=2**15)
    p.add_argument("--device", default="auto")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=_run_render)


def _run_render(args) -> int:
    from train.render import render_poses_file

    render_poses_file(args.checkpoint, args.poses, args.out, chunk=args.chunk,
                      device=_resolve_device(args.device), progress=not args.quiet)
    return 0


def _add_make_scene_parser(sub) -> None:
    p = sub.add_parser(
        "make-scene", help="write the built-in procedural scene as a course-format .npz",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("out", type=Path)
    p.add_argument("--size", type=_positive_int("--size"), default=100)
    p.add_argument("--views", type=_positive_int("--views"), default=100)
    p.set_defaults(run=_run_make_scene)


def _run_make_scene(args) -> int:
    from train.data import save_course_npz
    from train.procedural import make_procedural_scene

    if args.out.suffix != ".npz":
        raise UserError(f"{args.out}: output must end in .npz")
    scene = make_procedural_scene(size=args.size, views=args.views)
    save_course_npz(scene, args.out)
    print(f"wrote {args.out}: {scene.n_views} views at {scene.W}×{scene.H}")
    return 0


def _add_demo_parser(sub) -> None:
    p = sub.add_parser(
        "demo", help="train the fast preset on the procedural scene, export, and view it",
        description="What `make demo` runs: a timed fast-preset fit of the built-in scene, "
        "ONNX export, then the viewer (or a turntable GIF when there is no display).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("demo_out"))
    p.add_argument("--seconds", type=float, default=120.0, help="training time budget")
    p.add_argument("--size", type=_positive_int("--size"), default=100)
    p.add_argument("--frames", type=_positive_int("--frames"), default=36,
                   help="turntable frames when there is no display")
    p.add_argument("--no-window", action="store_true", help="never open a window")
    p.set_defaults(run=_run_demo)


def _run_demo(args) -> int:
    from train.demo import run_demo

    if not args.seconds > 0:
        raise UserError(f"--seconds must be > 0, got {args.seconds}")
    return run_demo(args.out, seconds=args.seconds, size=args.size,
                    window=False if args.no_window else None, frames=args.frames)


# ---------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="nerf-train",
        description="Train neural fields: fit a 2D image or a 3D scene (NeRF).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_image_parser(sub)
    _add_scene_parser(sub)
    _add_render_parser(sub)
    _add_make_scene_parser(sub)
    _add_demo_parser(sub)
    return parser


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except ValueError as error:  # config validation: a one-line message naming the option
        raise UserError(str(error)) from None


if __name__ == "__main__":
    sys.exit(main())

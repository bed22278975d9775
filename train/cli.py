"""`nerf-train`: fit an image or a scene, render a checkpoint, write the procedural scene.

Each command imports the modules that do its work when it runs: the training and rendering
modules pull in matplotlib, ~1 s on top of torch (0.9–1.3 s measured on the 2-core machine),
which `--help`, a bad argument and `make-scene` need not pay. torch itself (~3 s) loads with
the presets (`--preset` lists them), whose model configs live in the torch modules.

One parser and one runner per command (image, eval, render, make-scene, demo); the larger
commands live in modules of their own, added here beside the others: `scene` (its options,
runner and resume rules) in `train.scene_command`, `poses` in `train.poses_command`, `undistort`
in `train.undistort_command`.
"""

from __future__ import annotations

import argparse
import inspect
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from export.format.cli import (OneLineArgumentParser, int_list, non_negative_int,
                               positive_float, positive_int)
from export.format.errors import (UserError, check_folder_writable, check_memory,
                                 check_writable, cli_entry, ensure_dir)
from export.format.posefile import poses_to_file_frame, write_posed_npz
from export.format.scene_model import SceneModel
import train
from train.data import capture_kind, load_scene, save_course_npz
from train.images import load_image
from train.io import write_json
from train.llff import downscale_for_width
from train.poses_command import add_poses_parser
from train.procedural import make_procedural_scene
from train.undistort_command import add_undistort_parser

TRAIN_EXTRA = ("torch", "matplotlib", "skimage", "pycolmap")
"""The [train] extra's modules (pyproject.toml) that the commands import. The plain install
(the viewer) has none of them: without one, every command (and --help, whose --preset choices
live in torch modules) is one line saying what to install, exit 2, not a traceback."""

try:  # torch, through the presets' model configs too; main() names it when it is missing
    from train.perf import PRECISIONS, precision_note, resolve_device
    from train.scene_command import add_scene_parser
except ModuleNotFoundError as error:
    if error.name not in TRAIN_EXTRA:
        raise
    _MISSING = error.name
else:
    _MISSING = None


def needs_train_extra(module: str) -> UserError:
    return UserError(f"{module} is not installed: nerf-train needs the training extra, "
                     'pip install "nerf-onnx[train]" (in a clone: pip install ".[train]")')


def _command(sub, name: str, run, help: str):
    """A subcommand's parser (OneLineArgumentParser's, like its parent) that calls `run(args)`;
    its --help shows `help` and then `run`'s docstring."""
    parser = sub.add_parser(name, help=help, description=inspect.getdoc(run))
    parser.set_defaults(run=run)
    return parser


# ---------------------------------------------------------------------------- image

MAX_FREQUENCIES = 20
"""The most -L accepts: at 2^20·π the phase of a float32 coordinate is already off by ~0.2 rad."""


def _add_image_parser(sub) -> None:
    p = _command(sub, "image", _run_image,
                 "fit a 2D image with a positional-encoding MLP (handout part 1)")
    p.add_argument("image", type=Path, help="target image (PNG, JPEG or any Pillow format)")
    p.add_argument("--frequencies", "-L", type=non_negative_int, default=6,
                   help="positional-encoding frequencies L (0 = no encoding)")
    p.add_argument("--iterations", type=positive_int, default=10_000, help="training steps")
    p.add_argument("--lr", type=positive_float, default=5e-4, help="Adam learning rate")
    p.add_argument("--filter-size", type=positive_int, default=128,
                   help="width of the two hidden layers")
    p.add_argument("--seed", type=int, default=5670,
                   help="random seed of the initial weights")
    p.add_argument("--max-side", type=positive_int, default=None,
                   help="downscale (box filter) so the longer side is N pixels")
    p.add_argument("--precision", choices=PRECISIONS, default="auto",
                   help="training matmul precision; auto: bf16 autocast where the CPU has "
                        "AMX/AVX512-BF16 (or on a bf16 GPU), else fp32 (PSNR is always fp32)")
    p.add_argument("--out", type=Path, default=Path("runs/image"), help="output folder")
    p.add_argument("--device", default="cpu", help="cpu, cuda[:N] or auto")
    p.add_argument("--compare", type=int_list, default=None, metavar="L,L,...",
                   help="fit each L (e.g. 0,2,6) and write a side-by-side comparison figure")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _run_image(args) -> int:
    """Fit an MLP from normalised pixel coordinates to RGB (Adam + MSE). Writes
    reconstruction.png, psnr.png, comparison.png, checkpoint.pt and metrics.json."""
    # the command's modules load when it runs (module docstring: ~1 s of matplotlib)
    from train.fit_image import ImageFitConfig, fit_image, write_image_outputs
    from train.plots import side_by_side

    levels = args.compare if args.compare is not None else [args.frequencies]
    if any(level < 0 for level in levels):
        raise UserError(f"--compare: frequencies must be >= 0, got {levels}")
    if max(levels) > MAX_FREQUENCIES:
        raise UserError(f"-L/--compare {max(levels)}: at most {MAX_FREQUENCIES} frequencies "
                        f"(sin(2^L·π·x) is float32 noise beyond; 2^128 overflows to NaN)")
    device = resolve_device(args.device)
    target = load_image(args.image, max_side=args.max_side)  # validates before any output
    out = ensure_dir(args.out)
    H, W = target.shape[:2]
    print(f"{args.image}: {W}×{H} pixels, {args.iterations} iterations, "
          f"L ∈ {levels}, {precision_note(args.precision, device)} on {device}")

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


def _add_render_parser(sub) -> None:
    p = _command(sub, "render", _run_render,
                 "render poses with a trained checkpoint (torch reference)")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--poses", type=Path, required=True, help="course-format .npz (poses)")
    p.add_argument("--out", type=Path, required=True, help="output .npz")
    p.add_argument("--chunk", type=positive_int, default=2**15, help="samples per network call")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda[:N]")
    p.add_argument("--quiet", action="store_true")


def _run_render(args) -> int:
    """Render every pose of a course-format .npz with the torch reference
    renderer; saves float32 images, depth and opacity. Prints PSNR per view when the
    file has images."""
    from train.render import render_poses_file  # loads when the command runs (docstring)

    render_poses_file(args.checkpoint, args.poses, args.out, chunk=args.chunk,
                      device=resolve_device(args.device), progress=not args.quiet)
    return 0


def _add_eval_parser(sub) -> None:
    p = _command(sub, "eval", _run_eval,
                 "PSNR and SSIM of a checkpoint or an exported .onnx on a split's views")
    p.add_argument("model", type=Path, help="checkpoint.pt, or an exported .onnx")
    p.add_argument("data", help="the scene: an LLFF folder, a COLMAP folder, a nerf_synthetic "
                   "folder, a transforms.json, a .npz or 'procedural'")
    p.add_argument("--split", help="views to score: test (default where the data has one, "
                   "else all), val, train, all, or a join such as train+val; LLFF and COLMAP "
                   "folders: test is every 8th view")
    p.add_argument("--size", type=positive_int,
                   help="render and score at this width (default: the views' own)")
    p.add_argument("--downscale", type=positive_int, metavar="N",
                   help="LLFF or COLMAP folder, transforms.json: score its images_N/ views "
                        "(or the images resized N times; default for a real capture: the size "
                        "of the model's training views, said in a note)")
    p.add_argument("--background", choices=("black", "white"),
                   help="composite renders and images over this colour (default: the model's)")
    p.add_argument("--scale", type=positive_float,
                   help="scale camera translations (default: the model's training scale, which "
                        "its data_from_world records)")
    p.add_argument("--out", type=Path,
                   help="output folder (default: eval_<split> beside the model)")
    p.add_argument("--samples", type=positive_int,
                   help="samples per ray (default: the model's: its training samples × "
                        "the preset's render oversampling)")
    p.add_argument("--chunk", type=positive_int, default=2**15, help="samples per network call")
    p.add_argument("--device", default="auto", help="checkpoints: auto, cpu or cuda[:N]")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _run_eval(args) -> int:
    """Render every view of a split with the model (its own camera and size) and score it
    against the view's image, both over one background: PSNR and the standard SSIM per view
    and their means. MODEL is a checkpoint (the torch reference renderer) or an exported
    .onnx (the viewer's headless pipeline: what ships is what is scored). Writes
    metrics.json {psnr, ssim, per_view, split, size, background, seconds, model} and
    renders/<view>.png to --out, and prints a table."""
    # the command's modules load when it runs (module docstring); evaluate's SSIM brings
    # scipy (~1 s)
    from train.evaluate import (checkpoint_renderer, evaluate_views, views_from_scene,
                                write_outputs)
    from train.transforms import ALL, default_split, is_transforms_source

    data = Path(args.data)
    split = args.split or ("test" if capture_kind(data)
                           else default_split(data, "test")
                           if data.exists() and is_transforms_source(data) else ALL)
    out = args.out or args.model.parent / f"eval_{split}"
    check_folder_writable(out)  # before rendering every view, not after
    onnx = args.model.suffix == ".onnx"
    if onnx:
        render, metadata, close = onnx_renderer(args.model, args.chunk, args.samples)
    else:
        render, metadata = checkpoint_renderer(args.model, resolve_device(args.device),
                                               args.chunk, args.samples)
        close = None
    try:
        background = args.background or tuple(metadata.get("background", (0.0, 0.0, 0.0)))
        kind = SceneModel.from_dict(metadata.get("scene_model"), str(args.model)).kind
        # a capture's frame and scale come from its scene model's normalisation, not --scale
        folder = capture_kind(data) is not None
        capture = folder or kind != "object"
        downscale, size = args.downscale, args.size
        if folder and downscale is None and size is None:
            downscale = trained_downscale(data, metadata, args.quiet)
        elif capture and size is None and downscale is None:
            size, downscale = trained_size(data, split, metadata, args.quiet)
        scene = load_scene(args.data, size=size, background=background, split=split,
                           downscale=downscale, scene_model=kind,  # the model's own
                           scale=args.scale or (None if capture else trained_scale(metadata)))
        result = evaluate_views(render, views_from_scene(scene), progress=not args.quiet)
    finally:
        if close is not None:
            close()
    metrics = write_outputs(result, out, model=args.model, split=split,
                            background=scene.background)
    cameras = write_cameras(scene, metadata, Path(out) / "cameras.npz")
    print(f"{split}: PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']:.4f} over "
          f"{len(metrics['per_view'])} views in {metrics['seconds']:.1f} s -> "
          f"{Path(out) / 'metrics.json'}")
    if cameras is not None:
        print(f"the views' cameras and images -> {cameras} (nerf-view MODEL.onnx --headless "
              f"--poses {cameras} renders and scores them)")
    return 0


def trained_downscale(data: Path, metadata: dict, quiet: bool = False) -> int | None:
    """The --downscale of an LLFF or COLMAP folder at which its views are as wide as the
    model's training views (metadata "width"), said in a note; None (the folder's images/)
    when none is (`train.llff.downscale_for_width`)."""
    width = metadata.get("width")
    found = downscale_for_width(data, int(width)) if width else None
    if found is None:
        return None
    factor, where = found
    if not quiet:
        print(f"note: --downscale {factor}: {where} holds the {width}-pixel-wide views the "
              f"model was trained on (give --downscale or --size for another size)")
    return None if factor == 1 else factor


def trained_size(data: Path, split: str, metadata: dict, quiet: bool = False
                 ) -> tuple[int | None, int | None]:
    """(--size, --downscale) of a real capture's transforms.json at which its views are as
    wide as the model's training views (metadata "width"), said in a note: the downscaled
    copies (`transforms.downscaled_path`) of that width if the first frame has some, else that
    width; (None, None) (the files' size) when they are that wide already or the model
    records no width."""
    from train.images import image_size
    from train.transforms import downscaled_path, read_split

    def width_of(path: Path) -> int | None:  # None: the loader names a broken file
        size = image_size(path)
        return None if size is None else size[0]

    width = metadata.get("width")
    first = read_split(data, split).frames[0].image_path
    if not width or width_of(first) in (None, int(width)):
        return None, None
    for factor in DOWNSCALED_COPIES:
        copy = downscaled_path(first, factor)
        if copy.is_file() and width_of(copy) == int(width):
            if not quiet:
                print(f"note: --downscale {factor}: {copy.parent.name}/ holds the {width}-pixel-"
                      f"wide views the model was trained on (give --downscale or --size for "
                      f"another size)")
            return None, factor
    if not quiet:
        print(f"note: --size {width}: the width the model was trained at (give --size for "
              f"another)")
    return int(width), None


DOWNSCALED_COPIES = (2, 4, 8, 16)
"""The factors of the downscaled copies `trained_size` looks for (ns-process-data writes 2, 4
and 8)."""


def write_cameras(scene, metadata: dict, path: Path) -> Path | None:
    """The scored views as a poses file (course .npz: images over the background, poses in
    the frame poses files are in for this model, `posefile.poses_to_file_frame`), when they
    share one camera; None otherwise."""
    K = np.asarray(scene.camera(np.arange(scene.n_views)))
    if not np.allclose(K, K[:1]):
        return None
    return write_posed_npz(path, scene.images, poses_to_file_frame(scene.poses, metadata), K[0])


def trained_scale(metadata: dict) -> float | None:
    """The --scale a model's training data was loaded with: the inverse of the scale of its
    data_from_world (model world -> data file); None (the loader's default) when it records
    none or the identity, which is also what models from before the key read as."""
    T = metadata.get("data_from_world")
    scale = None if T is None else math.hypot(*(float(T[row][0]) for row in range(3)))
    return None if scale is None or math.isclose(scale, 1.0) else 1.0 / scale


def onnx_renderer(path: Path, chunk: int, samples: int | None = None):
    """(render, metadata, close) of an exported scene model through the viewer's headless
    pipeline (exact: no early stop, no baked grid; samples per ray: the model's, or
    `samples`). An entry point may cross packages, as
    `demo` does; the library modules of train/ never import viewer/."""
    from export.format.runtime import open_model  # onnxruntime and GL load only for .onnx
    from viewer.headless import HeadlessRenderer
    from viewer.pipeline import RenderSettings

    model = open_model(path)
    if model.metadata["kind"] == "image":
        raise UserError(f"{path}: an image model has no views to evaluate")
    renderer = HeadlessRenderer(model, RenderSettings(chunk=chunk, samples=samples))

    def render(pose, K, H, W):
        frame = renderer.render(pose, H, W, K)
        return frame.rgb, frame.opacity

    return render, model.metadata, renderer.close


def _add_make_scene_parser(sub) -> None:
    p = _command(sub, "make-scene", _run_make_scene,
                 "write the built-in procedural scene as a course-format .npz")
    p.add_argument("out", type=Path)
    p.add_argument("--size", type=positive_int, default=100, help="image width and height")
    p.add_argument("--views", type=positive_int, default=100, help="camera views")


def _run_make_scene(args) -> int:
    if args.out.suffix != ".npz":
        raise UserError(f"{args.out}: output must end in .npz")
    check_writable(args.out)
    pixels = args.size * args.size  # ~32 B per stored pixel, ~400 B per pixel of the view traced
    check_memory(args.views * pixels * 32 + pixels * 400,
                 f"--size {args.size} --views {args.views}")
    scene = make_procedural_scene(size=args.size, views=args.views)
    save_course_npz(scene, args.out)
    print(f"wrote {args.out}: {scene.n_views} views at {scene.W}×{scene.H}")
    return 0


def _add_demo_parser(sub) -> None:
    p = _command(sub, "demo", _run_demo,
                 "train the fast preset on the procedural scene, export, and view it")
    p.add_argument("--out", type=Path, default=Path("demo_out"),
                   help="folder for the run, the exported model and the turntable")
    p.add_argument("--seconds", type=positive_float, default=600.0,
                   help="training time cap (training stops earlier at --target-psnr)")
    p.add_argument("--target-psnr", type=positive_float, default=27.0, metavar="DB",
                   help="stop training once the held-out PSNR reaches this")
    p.add_argument("--size", type=positive_int, default=100,
                   help="procedural scene's image width and height")
    p.add_argument("--frames", type=positive_int, default=36,
                   help="turntable frames when there is no display")
    p.add_argument("--no-window", action="store_true", help="never open a window")


def _run_demo(args) -> int:
    """What `make demo` runs: a fast-preset fit of the built-in scene until its held-out
    PSNR reaches --target-psnr (at most --seconds), ONNX export, then the viewer (or a
    turntable GIF when there is no display)."""
    from train.demo import run_demo  # loads when the command runs (module docstring)

    return run_demo(args.out, seconds=args.seconds, size=args.size,
                    window=False if args.no_window else None, frames=args.frames,
                    target_psnr=args.target_psnr)


# ---------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="nerf-train",
        description="Train neural fields: fit a 2D image or a 3D scene (NeRF).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_image_parser(sub)
    add_scene_parser(sub, _command)
    _add_render_parser(sub)
    _add_eval_parser(sub)
    add_poses_parser(sub, _command)
    add_undistort_parser(sub, _command)
    _add_make_scene_parser(sub)
    _add_demo_parser(sub)
    return parser


@cli_entry
def main(argv: list[str] | None = None) -> int:
    if _MISSING is not None:
        raise needs_train_extra(_MISSING)
    started_at = command_started(argv)
    args = build_parser().parse_args(argv)
    args.argv = sys.argv[1:] if argv is None else list(argv)  # what `--nproc` relaunches
    args.started_at = started_at
    try:
        return args.run(args)
    except ValueError as error:  # config validation: a one-line message naming the option
        raise UserError(str(error)) from None
    except ModuleNotFoundError as error:  # a command's own imports: matplotlib, scikit-image
        if error.name not in TRAIN_EXTRA:
            raise
        raise needs_train_extra(error.name) from None


def command_started(argv: list[str] | None) -> float:
    """perf_counter at the command's start, where `--time-budget` counts from: the process's
    first import of the package for the command line itself (argv None: its imports take
    ~2 s, 4 % of a one-minute budget), or a `--nproc` worker's launcher's start
    (train.LAUNCHED_AT, Unix time: torch's launcher and the workers' own start-up come before
    their first import); now for a call from Python (a test, a script) in a process that may
    have run for hours."""
    if argv is not None:
        return time.perf_counter()
    launched_at = os.environ.get(train.LAUNCHED_AT)
    if launched_at is None:
        return train.IMPORTED_AT
    return time.perf_counter() - (time.time() - float(launched_at))


if __name__ == "__main__":
    sys.exit(main())

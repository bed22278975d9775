"""`nerf-train`: fit an image or a scene, render a checkpoint, write the procedural scene.

Each command imports the modules that do its work when it runs: the training and rendering
modules pull in matplotlib, ~1 s on top of torch (0.9–1.3 s measured on the 2-core machine),
which `--help`, a bad argument and `make-scene` need not pay. torch itself (~3 s) loads with
the presets (`--preset` lists them), whose model configs live in the torch modules.

Length: one parser and one runner per command (image, scene, eval, render, make-scene, demo;
`poses` lives in `train.poses_command`, the first command split out),
plus the scene command's resume rules; every function is short, the module is long because
the commands are many (~750 lines). The next split is the scene command's parser, runner and
resume rules into a module of their own, as `poses` now is.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import shlex
import sys
from pathlib import Path

import numpy as np

from export.format.cli import (OneLineArgumentParser, int_list, non_negative_float,
                               non_negative_int, positive_float, positive_int)
from export.format.errors import (UserError, check_folder_writable, check_memory,
                                 check_writable, cli_entry, ensure_dir)
from export.format.posefile import poses_to_file_frame, write_posed_npz
from export.format.scene_model import SceneModel
from train.colmap import is_colmap_folder
from train.data import load_scene, save_course_npz
from train.images import load_image
from train.io import write_json
from train.llff import is_llff_folder
from train.masks import apply_masks
from train.poses_command import add_poses_parser
from train.procedural import make_procedural_scene
from train.undistort_command import add_undistort_parser

TRAIN_EXTRA = ("torch", "matplotlib", "skimage", "pycolmap")
"""The [train] extra's modules (pyproject.toml) that the commands import. The plain install
(the viewer) has none of them: without one, every command (and --help, whose --preset choices
live in torch modules) is one line saying what to install, exit 2, not a traceback."""

try:  # torch, through the presets' model configs too; main() names it when it is missing
    import torch

    from train import distributed
    from train.checkpoint import MODEL_KINDS, load_checkpoint
    from train.perf import PRECISIONS, resolve_precision
    from train.presets import (PRESETS, SCENE_MODEL_CHANGES, ScenePreset, for_scene_model,
                               get_preset)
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


def _resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise UserError(f"--device must be auto, cpu or cuda[:N], got {device!r}")
    return device


def _precision_note(precision: str, device: str) -> str:
    """"fp32", "bf16", or "auto → fp32" naming what auto chose on this device."""
    chosen = resolve_precision(precision, device)
    return chosen if chosen == precision else f"{precision} → {chosen}"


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
    device = _resolve_device(args.device)
    target = load_image(args.image, max_side=args.max_side)  # validates before any output
    out = ensure_dir(args.out)
    H, W = target.shape[:2]
    print(f"{args.image}: {W}×{H} pixels, {args.iterations} iterations, "
          f"L ∈ {levels}, {_precision_note(args.precision, device)} on {device}")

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


FROM_PRESET = " (default: from --preset)"
"""Help suffix of the options that override a preset's field: their default is the preset's."""


def _add_scene_parser(sub) -> None:
    p = _command(sub, "scene", _run_scene, "train a NeRF on a scene (handout part 2)")
    p.add_argument("data", help="scene .npz, nerf_synthetic folder, transforms.json (or its "
                   "folder), or 'procedural'")
    p.add_argument("--preset", choices=sorted(PRESETS),
                   help="training recipe (default: course; with --resume: the checkpoint's); "
                        "options below override its fields")
    _add_preset_arguments(p)
    _add_scene_data_arguments(p)
    _add_scene_run_arguments(p)


def _rendered_at(preset) -> str:
    """" (rendered at 128)" where the rendered model samples more than training does."""
    return f" (rendered at {preset.render_samples})" if preset.render_oversampling > 1 else ""


def _per_preset(field: str) -> str:
    """"course 0, fast 0; fast on forward and unbounded scenes 0.002": a preset field's value
    in each preset that sets it, then where a scene model changes it (SCENE_MODEL_CHANGES),
    for --help."""
    values = [f"{name} {getattr(preset, field):g}" for name, preset in sorted(PRESETS.items())
              if getattr(preset, field) is not None]
    by_value: dict[tuple[str, float], list[str]] = {}
    for (name, kind), changes in SCENE_MODEL_CHANGES.items():
        if field in changes:
            by_value.setdefault((name, changes[field]), []).append(kind)
    scenes = [f"{name} on {' and '.join(kinds)} scenes {value:g}"
              for (name, value), kinds in by_value.items()]
    return ", ".join(values) + ("; " + ", ".join(scenes) if scenes else "")


def _add_preset_arguments(p) -> None:
    """`scene`'s options that override a field of the preset (default None: the preset's)."""
    p.add_argument("--iterations", type=positive_int, help="training steps" + FROM_PRESET)
    p.add_argument("--lr", type=positive_float,
                   help="Adam learning rate; the fast field's grids' (default: from --preset: "
                        + _per_preset("lr") + ")")
    p.add_argument("--network-lr", type=positive_float,
                   help="the fast field's MLPs' learning rate (default: from --preset: "
                        + _per_preset("network_lr") + ")")
    p.add_argument("--lr-warmup", type=non_negative_int, metavar="STEPS",
                   help="raise the learning rate linearly over the first STEPS steps, 0 for "
                        "none (default: from --preset: " + _per_preset("lr_warmup") + ")")
    p.add_argument("--samples", type=positive_int,
                   help="samples per ray while training (default: from --preset: "
                        + _per_preset("n_samples") + ")")
    p.add_argument("--near", type=non_negative_float,
                   help="near bound of every ray (default: from --preset, else the scene's)")
    p.add_argument("--far", type=positive_float,
                   help="far bound of every ray (default: from --preset, else the scene's)")
    p.add_argument("--rays-per-batch", type=positive_int,
                   help="random rays across all images per step (default: from --preset; "
                        "course: one whole image)")
    p.add_argument("--eval-every", type=positive_int,
                   help="evaluate the held-out views every N iterations (default: from "
                        "--preset; fast: every 500 while evaluating stays under 10%% of the "
                        "run's time, so large images are not mostly evaluated; given: every N)")
    p.add_argument("--precision", choices=PRECISIONS,
                   help="matmul precision (auto: bf16 where the hardware has it, else fp32)"
                        + FROM_PRESET)
    p.add_argument("--chunk", type=positive_int, help="samples per network call" + FROM_PRESET)
    p.add_argument("--width", type=positive_int,
                   help="MLP width (default: from --preset; course: 256; fast: its 64-wide "
                        "density and colour MLPs)")
    p.add_argument("--background-opacity", type=non_negative_float, metavar="W",
                   help="fast preset: L1 weight on the opacity of background pixels' rays "
                        "(0 = off)" + FROM_PRESET)
    p.add_argument("--pixel-jitter", action=argparse.BooleanOptionalAction, default=None,
                   help="fast preset: train on rays through random points of their pixels "
                        "(off: it costs held-out PSNR, see BENCHMARKS.md)" + FROM_PRESET)
    p.add_argument("--render-oversampling", type=positive_int, metavar="K",
                   help="render the trained model (evaluation, checkpoint, ONNX) with K × "
                        "--samples per ray (default: from --preset: "
                        + _per_preset("render_oversampling") + ")")
    p.add_argument("--distortion-weight", type=non_negative_float, metavar="W",
                   help="fast field: weight of the distortion loss (compact weights along each "
                        "ray, no fog; default: " + _per_preset("distortion_weight") + ")")
    p.add_argument("--tv-weight", type=non_negative_float, metavar="W",
                   help="fast preset: weight of the total-variation penalty on its feature "
                        "grids (0 = off)" + FROM_PRESET)
    p.add_argument("--seed", type=int, help="random seed of the initial weights and of the "
                   "rays drawn" + FROM_PRESET)
    p.add_argument("--perturb", action=argparse.BooleanOptionalAction, default=None,
                   help="jitter samples inside their bins while training" + FROM_PRESET)


def _add_scene_data_arguments(p) -> None:
    """`scene`'s options on how the data is loaded and split."""
    p.add_argument("--holdout", type=int_list, metavar="I,J,...",
                   help="held-out test views (default: 5 spread views)")
    p.add_argument("--size", type=positive_int, help="load images at this width")
    p.add_argument("--background", default="black", choices=("black", "white", "random"),
                   help="composite RGBA inputs over this colour; random: over a fresh colour "
                        "per training ray (RGBA data), evaluated and viewed over white")
    p.add_argument("--split", help="views of a nerf_synthetic folder or transforms.json: train, "
                   "val, test, all or a join such as train+val; of an LLFF or COLMAP folder: "
                   "train, test (every 8th view) or all (default: train where the data has one, else all)")
    p.add_argument("--scale", type=positive_float,
                   help="scale camera translations (default: 1/3 for nerf_synthetic, else 1)")
    p.add_argument("--downscale", type=positive_int, metavar="N",
                   help="LLFF or COLMAP folder: its images_N/ (or images/ resized N times; "
                        "default: images/)")
    p.add_argument("--scene", choices=("object", "forward", "unbounded"), dest="scene_model",
                   help="scene model of a real capture (LLFF, COLMAP folder or transforms.json): "
                        "forward (NDC: forward-facing captures, the room behind included), "
                        "unbounded (contracted space: captures all around a place, the room "
                        "included) or object (a box around an object; default: forward when "
                        "the cameras face one way, else unbounded, or object when the views "
                        "show a uniform background; nerf_synthetic and .npz data are objects)")
    p.add_argument("--masks", type=Path, metavar="DIR",
                   help="one mask image per view (<name>.png or mask_<name>.png, white = "
                        "object): the views' alpha, for the visual hull and --background")


def _add_scene_run_arguments(p) -> None:
    """`scene`'s options on the run: its budget, resuming, checkpoints, where and on what."""
    p.add_argument("--time-budget", type=positive_float, metavar="SECONDS",
                   help="stop after this much wall time in all (evaluation included; with "
                        "--resume it counts the earlier runs' seconds too)")
    p.add_argument("--resume", action="store_true",
                   help="continue from --out/checkpoint.pt with its preset, model and training "
                        "fields (options given again override them, with a note)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run --out holds (without it, or --resume, a folder that "
                        "holds a checkpoint.pt is refused)")
    p.add_argument("--checkpoint-every", type=positive_float, default=60.0, metavar="SECONDS",
                   help="also write checkpoint.pt this often between evaluations (Ctrl-C and "
                        "SIGTERM write one too)")
    p.add_argument("--plot-poses", action="store_true", help="also write poses.png")
    p.add_argument("--out", type=Path, default=Path("runs/scene"),
                   help="run folder: checkpoint.pt, metrics.json, renders")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda[:N]")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--nproc", type=positive_int, default=1,
                   help="data-parallel workers on this machine, started through "
                        "torch.distributed.run (ignored inside torchrun, which sets the ranks)")
    p.add_argument("--timeout", type=positive_float, default=distributed.DEFAULT_TIMEOUT,
                   metavar="SECONDS",
                   help="several ranks: how long one waits for the others before it stops")


def _run_scene(args) -> int:
    """Train a NeRF. DATA is a course-format .npz, a tiny_nerf .npz, a nerf_synthetic
    folder (transforms_{train,val,test}.json + PNGs), a nerfstudio or instant-ngp
    transforms.json (or its folder) or 'procedural' (the built-in scene). Writes
    checkpoint.pt, psnr.png, test_view.png and metrics.json to --out.

    Runs never overwrite each other: an --out folder that holds a checkpoint.pt is refused
    unless --resume (continue it) or --overwrite (replace it). checkpoint.pt is written before
    the first step, at every evaluation and every --checkpoint-every seconds; Ctrl-C (exit 130)
    and SIGTERM (exit 143) write one and print the command that resumes it.

    Under torchrun (or --nproc N) each rank trains on its share of every ray batch and rank 0
    alone evaluates and writes (README, "More than one machine")."""
    if args.nproc > 1 and not distributed.launched():
        return distributed.launch_local(args.nproc, args.argv)
    # the command's modules load when it runs (module docstring: ~1 s of matplotlib)
    from train.fit_scene import (check_grid_memory, check_split, train_scene,
                                 write_scene_outputs)
    from train.stopping import TrainingInterrupted

    checkpoint = _check_run_folder(args)
    world, device = distributed.init(_resolve_device(args.device), args.timeout)
    scene = _training_scene(args)
    if args.resume:
        preset, holdout = _resumed_preset(args, checkpoint, scene)
    else:
        preset, holdout = _scene_preset(args), args.holdout
        given = {field for field, option in _TRAINING_OPTIONS.items()
                 if getattr(args, option, None) is not None}
        preset, changes = for_scene_model(preset, _scene_model_kind(scene), given)
        if changes and world.is_main():
            print(f"scene model {_scene_model_kind(scene)}: "
                  + ", ".join(f"{field} {value:g}" for field, value in changes.items())
                  + " (presets.SCENE_MODEL_CHANGES; options given on the command line win)")
    preset.validate()
    check_split(scene, preset, holdout)  # --holdout, near/far: before writing anything
    if device == "cpu":  # the host's memory (a GPU's is not checked)
        _check_step_memory(scene, preset)
        check_grid_memory(scene, preset, holdout, args.downscale, world.local_size)
    main = world.is_main()
    out = ensure_dir(args.out) if main else args.out
    ranks = f" × {world.size} ranks" if world.distributed else ""
    if main:
        print(f"{scene.name}: {scene.n_views} views at {scene.W}×{scene.H}, scene model "
              f"{_scene_model_kind(scene)}, preset "
              f"{preset.name}, {preset.iterations} iterations, {preset.n_samples} samples"
              f"{_rendered_at(preset)}, "
              f"{_precision_note(preset.precision, device)} on {device}{ranks}")
    try:
        result = train_scene(scene, preset, out_dir=out, holdout=holdout, device=device,
                             resume=checkpoint if args.resume else None,
                             time_budget=args.time_budget, progress=not args.quiet,
                             checkpoint_every=args.checkpoint_every, world=world)
    except TrainingInterrupted as stop:
        if not main:
            return stop.exit_code
        print(f"\nnerf-train: {stop}: checkpoint written to {stop.checkpoint}; resume with\n"
              f"  {_resume_command(args)}", file=sys.stderr)
        return stop.exit_code
    finally:
        distributed.shutdown(world)
    if not main:
        return 0
    write_scene_outputs(result, scene, holdout, out, plot_poses=args.plot_poses)
    views = ", ".join(f"{p:.2f}" for p in result.per_view)
    print(f"held-out PSNR {result.test_psnr:.2f} dB (views: {views}) after {result.iteration} "
          f"iterations, {result.seconds:.0f} s -> {out}")
    return 0


def _scene_model_kind(scene) -> str:
    return (scene.scene_model or SceneModel()).kind


def _check_run_folder(args) -> Path:
    """The run's checkpoint path, after refusing a folder that holds a run unless --resume or
    --overwrite says what to do with it."""
    checkpoint = args.out / "checkpoint.pt"
    if args.resume and args.overwrite:
        raise UserError("--resume continues the run in --out, --overwrite replaces it: give one")
    if args.resume and not checkpoint.is_file():
        raise UserError(f"--resume: {checkpoint} does not exist")
    if not args.resume and not args.overwrite and checkpoint.exists():
        raise UserError(f"--out {args.out} already holds a run ({checkpoint}): continue it with "
                        f"--resume, replace it with --overwrite, or choose another --out")
    return checkpoint


def _check_step_memory(scene, preset) -> None:
    """Refuse up front a training step that cannot fit (--samples 100000000 ended in torch's
    allocation traceback): a step keeps every sample's hidden activations for the backward
    pass, so its samples × one hidden layer and that layer's gradient (float32) is a lower
    bound of its memory, and nothing that fits is refused."""
    rays = preset.rays_per_batch or scene.H * scene.W
    width = getattr(preset.model, "hidden", getattr(preset.model, "width", 1))
    check_memory(rays * preset.n_samples * width * 8,
                 f"--samples {preset.n_samples} on {rays} rays per step (--rays-per-batch, "
                 f"--size) through a {width}-wide MLP")


def _training_scene(args):
    """The scene `scene` trains on (--background random: loaded over the colour it is scored
    on, its alpha kept for the per-ray colours)."""
    random_background = args.background == "random"
    args.random_background = True if random_background else None  # a preset field
    try:
        scene = load_scene(args.data, size=args.size, scale=args.scale, split=args.split,
                           downscale=args.downscale, scene_model=args.scene_model,
                           background=RANDOM_BACKGROUND_SHOWN if random_background
                           else args.background)
        return scene if args.masks is None else apply_masks(scene, args.masks)
    except MemoryError:  # the view count and aspect are known only while loading
        raise UserError(f"{args.data}: not enough memory to load its views"
                        + (f" at --size {args.size}" if args.size else "")) from None


# ScenePreset field -> the `scene` option that sets it (and its argparse name)
_TRAINING_OPTIONS = {
    "iterations": "iterations", "lr": "lr", "network_lr": "network_lr", "lr_warmup": "lr_warmup",
    "n_samples": "samples", "near": "near", "far": "far", "rays_per_batch": "rays_per_batch",
    "eval_every": "eval_every",
    "precision": "precision", "chunk": "chunk", "seed": "seed", "perturb": "perturb",
    "background_opacity": "background_opacity", "tv_weight": "tv_weight",
    "distortion_weight": "distortion_weight", "render_oversampling": "render_oversampling",
    "pixel_jitter": "pixel_jitter", "random_background": "random_background",
}
RANDOM_BACKGROUND_SHOWN = "white"
"""What a --background random run's views are composited over for evaluation and viewing (the
nerf_synthetic benchmark's colour)."""


def _scene_preset(args):
    """The preset of a new run: --preset (course) with the options given."""
    preset = get_preset(args.preset or "course")
    model = preset.model
    if args.width:
        field = "hidden" if hasattr(model, "hidden") else "width"
        model = dataclasses.replace(model, **{field: args.width})
    preset = preset.replace(model=model, **{field: getattr(args, option)
                                             for field, option in _TRAINING_OPTIONS.items()})
    if args.eval_every is not None:  # asked for: every one of them (no eval_share cap)
        preset = dataclasses.replace(preset, eval_share=None)
    return preset


def _resumed_preset(args, checkpoint: Path, scene):
    """(preset, holdout) of the run `checkpoint` holds: its preset, model and every training
    field, with the options given again applied (a printed note each). UserError for what
    cannot change mid-run: the model kind or size, the scene, its image size, the held-out
    views, or a --time-budget already spent."""
    payload = load_checkpoint(checkpoint)
    rc = payload.get("render_config") or {}
    config = rc.get("train_config")
    if payload["kind"] not in ("nerf", "fast") or not isinstance(config, dict):
        raise UserError(f"{checkpoint}: not a scene run's checkpoint (kind {payload['kind']!r})")
    kind, name = payload["kind"], config.get("name")
    if args.preset is not None and PRESETS[args.preset].kind != kind:
        raise UserError(f"--preset {args.preset} trains a {PRESETS[args.preset].kind} model but "
                        f"{checkpoint} holds a {kind} model; start a new run in another --out")
    fields = {f.name for f in dataclasses.fields(ScenePreset)} - {"model"}
    preset = dataclasses.replace(
        PRESETS[name] if name in PRESETS else ScenePreset(),
        model=MODEL_KINDS[kind][0](**payload["model_config"]),
        **{k: v for k, v in config.items() if k in fields})
    width = getattr(preset.model, "hidden", getattr(preset.model, "width", None))
    if args.width and args.width != width:
        raise UserError(f"--width {args.width}: {checkpoint} holds a model of another width; "
                        f"the width cannot change when resuming")
    if (scene.H, scene.W) != (rc.get("height"), rc.get("width")):
        raise UserError(f"--resume: {checkpoint} was trained at {rc.get('width')}×"
                        f"{rc.get('height')} pixels, {scene.name} loads at {scene.W}×{scene.H}; "
                        f"give the --size of that run")
    holdout = [int(i) for i in rc.get("holdout", [])]
    if args.holdout is not None and sorted(args.holdout) != holdout:
        raise UserError(f"--holdout {args.holdout}: the run holds out views {holdout}; the "
                        f"held-out views cannot change when resuming")
    train_idx = [i for i in range(scene.n_views) if i not in holdout]
    poses = np.asarray(rc.get("poses", []), np.float64)
    if poses.shape != (len(train_idx), 4, 4) or not np.allclose(
            poses, scene.poses[train_idx], atol=1e-4):
        raise UserError(f"--resume: {checkpoint} was trained on another scene than {scene.name} "
                        f"(its cameras differ; check DATA, --scale)")
    changes = {}
    for field, option in _TRAINING_OPTIONS.items():
        value = getattr(args, option)
        if value is not None and value != getattr(preset, field):
            flag = "--" + option.replace("_", "-")
            print(f"note: {flag} {value} overrides the checkpoint's {getattr(preset, field)}")
            changes[field] = value
    seconds = float((payload.get("metrics") or {}).get("seconds", 0.0))
    print(f"resuming {checkpoint} at iteration {payload['iteration']} ({seconds:.0f} s so far): "
          f"preset {preset.name}, model and training fields from the checkpoint")
    if args.time_budget is not None:
        if seconds >= args.time_budget:
            raise UserError(f"--time-budget {args.time_budget:g}: the run has trained "
                            f"{seconds:.0f} s already (the budget counts them); give a larger one")
        print(f"note: --time-budget {args.time_budget:g} s counts those {seconds:.0f} s: "
              f"{args.time_budget - seconds:.0f} s left")
    return preset.replace(**changes), holdout


def _resume_command(args) -> str:
    """The command line that continues an interrupted run (its checkpoint has the rest)."""
    command = ["nerf-train", "scene", str(args.data), "--out", str(args.out), "--resume"]
    for option in ("size", "scale", "background", "time_budget"):
        value = getattr(args, option, None)
        if value is not None:
            command += ["--" + option.replace("_", "-"), f"{value:g}" if isinstance(value, float)
                        else str(value)]
    return shlex.join(command)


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
                      device=_resolve_device(args.device), progress=not args.quiet)
    return 0


def _add_eval_parser(sub) -> None:
    p = _command(sub, "eval", _run_eval,
                 "PSNR and SSIM of a checkpoint or an exported .onnx on a split's views")
    p.add_argument("model", type=Path, help="checkpoint.pt, or an exported .onnx")
    p.add_argument("data", help="the scene: nerf_synthetic folder, transforms.json, .npz or "
                   "'procedural'")
    p.add_argument("--split", help="views to score: test (default where the data has one, "
                   "else all), val, train, all, or a join such as train+val; LLFF: test is "
                   "every 8th view")
    p.add_argument("--size", type=positive_int,
                   help="render and score at this width (default: the views' own)")
    p.add_argument("--downscale", type=positive_int, metavar="N",
                   help="LLFF or COLMAP folder: score its images_N/ views (default: images/)")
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
    split = args.split or ("test" if is_llff_folder(data) or is_colmap_folder(data)
                           else default_split(data, "test")
                           if data.exists() and is_transforms_source(data) else ALL)
    out = args.out or args.model.parent / f"eval_{split}"
    check_folder_writable(out)  # before rendering every view, not after
    onnx = args.model.suffix == ".onnx"
    if onnx:
        render, metadata, close = onnx_renderer(args.model, args.chunk, args.samples)
    else:
        render, metadata = checkpoint_renderer(args.model, _resolve_device(args.device),
                                               args.chunk, args.samples)
        close = None
    try:
        background = args.background or tuple(metadata.get("background", (0.0, 0.0, 0.0)))
        kind = SceneModel.from_dict(metadata.get("scene_model"), str(args.model)).kind
        # a capture's frame and scale come from its scene model's normalisation, not --scale
        capture = is_llff_folder(data) or is_colmap_folder(data) or kind != "object"
        scene = load_scene(args.data, size=args.size, background=background, split=split,
                           downscale=args.downscale, scene_model=kind,  # the model's own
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
    _add_scene_parser(sub)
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
    args = build_parser().parse_args(argv)
    args.argv = sys.argv[1:] if argv is None else list(argv)  # what `--nproc` relaunches
    try:
        return args.run(args)
    except ValueError as error:  # config validation: a one-line message naming the option
        raise UserError(str(error)) from None
    except ModuleNotFoundError as error:  # a command's own imports: matplotlib, scikit-image
        if error.name not in TRAIN_EXTRA:
            raise
        raise needs_train_extra(error.name) from None


if __name__ == "__main__":
    sys.exit(main())

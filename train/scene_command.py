"""`nerf-train scene`: train a NeRF on a scene, a new run or a resumed one.

The parser (the options that override a preset's fields, how the data loads and splits, the
run's budget and folder), the runner, and the rules for resuming a run (what a checkpoint
fixes, what an option given again may change); `train.cli` adds the command beside the others.
The work is in `train.fit_scene` (the loop), `train.data` (the loaders) and `train.presets`.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from pathlib import Path

import numpy as np

from export.format.cli import (int_list, non_negative_float, non_negative_int, positive_float,
                               positive_int)
from export.format.errors import UserError, check_memory, ensure_dir
from export.format.scene_model import FORWARD, UNBOUNDED, SceneModel
from train import distributed
from train.checkpoint import MODEL_KINDS, load_checkpoint
from train.data import capture_kind, load_scene
from train.masks import apply_masks
from train.perf import PRECISIONS, precision_note, resolve_device
from train.presets import (PRESETS, SCENE_MODEL_CHANGES, ScenePreset, for_scene_model,
                           get_preset)

FROM_PRESET = " (default: from --preset)"
"""Help suffix of the options that override a preset's field: their default is the preset's."""


def add_scene_parser(sub, command) -> None:
    """Add `scene` to the subparsers `sub`; `command(sub, name, run, help)` makes the parser."""
    p = command(sub, "scene", run_scene, "train a NeRF on a scene (handout part 2)")
    p.add_argument("data", help="the scene: an LLFF folder (poses_bounds.npy), a COLMAP "
                   "folder (sparse/0/), a nerf_synthetic folder, a transforms.json (or its "
                   "folder), a scene .npz, or 'procedural'")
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
                   "train, test (every 8th view) or all (default: train where the data has "
                   "one, else all)")
    p.add_argument("--scale", type=positive_float,
                   help="scale camera translations (default: 1/3 for nerf_synthetic, else 1)")
    p.add_argument("--downscale", type=positive_int, metavar="N",
                   help="LLFF or COLMAP folder: its images_N/ (or images/ resized N times; "
                        "default: images/); transforms.json: each image's copy in the folder "
                        "beside its own named _N (nerfstudio's images_N/), or the image "
                        "resized N times")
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
                   help="the command's wall time in all: start-up, loading, every "
                        "evaluation and the outputs included (with --resume it counts the "
                        "earlier runs' seconds too)")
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


def run_scene(args) -> int:
    """Train a NeRF. DATA is an LLFF folder (poses_bounds.npy + images/, images_N/), a
    COLMAP folder (sparse/0/ + images/), a nerf_synthetic folder
    (transforms_{train,val,test}.json + PNGs), a nerfstudio or instant-ngp transforms.json
    (or its folder), a course-format or tiny_nerf .npz, or 'procedural' (the built-in scene).
    Writes checkpoint.pt, psnr.png, test_view.png and metrics.json to --out.

    Runs never overwrite each other: an --out folder that holds a checkpoint.pt is refused
    unless --resume (continue it) or --overwrite (replace it). checkpoint.pt is written before
    the first step, at every evaluation and every --checkpoint-every seconds; Ctrl-C (exit 130)
    and SIGTERM (exit 143) write one and print the command that resumes it.

    Under torchrun (or --nproc N) each rank trains on its share of every ray batch and rank 0
    alone evaluates and writes (README, "More than one machine")."""
    if args.nproc > 1 and not distributed.launched():
        return distributed.launch_local(args.nproc, args.argv, args.started_at)
    # the command's modules load when it runs (module docstring: ~1 s of matplotlib)
    from train.fit_scene import (check_grid_memory, check_split, train_scene,
                                 write_scene_outputs)
    from train.stopping import TrainingInterrupted

    checkpoint = _check_run_folder(args)
    world, device = distributed.init(resolve_device(args.device), args.timeout)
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
              f"{_scene_model_kind(scene)}{_why_scene_model(args, scene)}, preset "
              f"{preset.name}, {preset.iterations} iterations, {preset.n_samples} samples"
              f"{_rendered_at(preset)}, "
              f"{precision_note(preset.precision, device)} on {device}{ranks}")
    try:
        result = train_scene(scene, preset, out_dir=out, holdout=holdout, device=device,
                             resume=checkpoint if args.resume else None,
                             time_budget=args.time_budget, progress=not args.quiet,
                             checkpoint_every=args.checkpoint_every, world=world,
                             started_at=args.started_at)  # cli.command_started: the imports count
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
    _summary(result, args.time_budget, out, resumed=bool(args.resume))
    return 0


def _summary(result, time_budget: float | None, out, resumed: bool = False) -> None:
    """The run's last lines: its held-out PSNR, and notes where its last evaluation scored a
    subset of the pixels or the run went over its time budget (`resumed`: the seconds before
    its first step are the earlier runs' too)."""
    from train.fit_scene import BUDGET_TOLERANCE, FINAL_EVAL_SHARE  # loaded by the run already

    views = ", ".join(f"{p:.2f}" for p in result.per_view)
    steps = f"{result.iteration} iteration{'' if result.iteration == 1 else 's'}"
    print(f"held-out PSNR {result.test_psnr:.2f} dB (views: {views}) after {steps}, "
          f"{result.seconds:.0f} s -> {out}")
    if result.final_stride > 1:
        k = result.final_stride
        print(f"note: that PSNR (and test_view.png) is of one pixel in each {k}×{k} block: "
              f"every pixel was expected to take over {FINAL_EVAL_SHARE:.0%} of --time-budget; "
              f"nerf-train eval scores them all")
    if time_budget is not None and result.seconds > (1 + BUDGET_TOLERANCE) * time_budget:
        before = ("the runs it resumes, loading the views and the checkpoint" if resumed
                  else "loading the views, building the model, scoring the untrained one")
        print(f"note: the run took {result.seconds:.0f} s, over its --time-budget of "
              f"{time_budget:g} s; {result.first_step_at:.0f} s of it went before the first "
              f"step ({before})")


def _scene_model_kind(scene) -> str:
    return (scene.scene_model or SceneModel()).kind


CHOSEN_BECAUSE = {FORWARD: "the cameras face one way", UNBOUNDED: "the cameras look around a place"}
"""Why the loaders chose a warped scene model (`train.llff.choose_scene_model`'s rule)."""


def _why_scene_model(args, scene) -> str:
    """" (why; --scene to choose)" for a warped scene model the loader chose, else ""."""
    kind = _scene_model_kind(scene)
    if args.scene_model is not None or kind not in CHOSEN_BECAUSE:
        return ""
    return f" ({CHOSEN_BECAUSE[kind]}; --scene to choose)"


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
    if preset.rays_per_batch is None:  # the course recipe: a whole image a step
        what = f"--preset {preset.name}'s step of one whole {scene.W}×{scene.H} image"
        remedy = ("train on random rays instead (--rays-per-batch 4096), on smaller views "
                  "(--size, --downscale) or with the CPU recipe (--preset fast)")
    else:
        what = f"a step of {rays} rays"
        remedy = "ask for fewer (--rays-per-batch) or fewer --samples"
    check_memory(rays * preset.n_samples * width * 8,
                 f"{what} at --samples {preset.n_samples} through a {width}-wide MLP", remedy)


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
                        f"give the {'--downscale' if capture_kind(scene.name) else '--size'} "
                        f"of that run")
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
    """The command line that continues an interrupted run: every option on how the data
    loads (the checkpoint has the rest, and refuses a scene loaded otherwise) and the budget."""
    command = ["nerf-train", "scene", str(args.data), "--out", str(args.out), "--resume"]
    for option, flag in _RESUMED_OPTIONS.items():
        value = getattr(args, option, None)
        if value is not None:
            command += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    return shlex.join(command)


_RESUMED_OPTIONS = {"size": "--size", "scale": "--scale", "background": "--background",
                    "split": "--split", "downscale": "--downscale", "scene_model": "--scene",
                    "masks": "--masks", "time_budget": "--time-budget"}
"""argparse name -> the flag `_resume_command` repeats."""

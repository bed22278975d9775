"""`nerf-view`: show an exported model in a window, or render it headless. Parses arguments and
calls viewer.headless / viewer.app; the only logic here is which of them to call."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from export.format.cli import (OneLineArgumentParser, finite_float, int_at_least, int_list,
                               non_negative_float, positive_float, positive_int)
from export.format.errors import UserError, check_writable, cli_entry
from export.format.posefile import read_poses_file
from export.format.runtime import DEFAULT_CHUNK, open_model
from viewer import headless
from viewer.bake import DEFAULT_SIGMA_DELTA, REFINE_SIGMA_DELTA
from viewer.camera_path import DEFAULT_FPS, DEFAULT_SECONDS, GENERATED, generated_path
from viewer.headless import (IMAGE_SUFFIXES, VIDEO_SUFFIXES, VIEWS, check_path_outputs,
                             check_video_output)
from viewer.path_formats import (NGP_OFFSET, NGP_SCALE, check_path_file_options, path_cameras,
                                 read_path_file)
from viewer.pipeline import (DEFAULT_BLOCK_SAMPLES, MIN_MOVING_SAMPLES, MOVING_SHARE,
                             WINDOW_EARLY_STOP, RenderSettings,
                             check_render_memory)
from viewer.script import MAX_WINDOW_SIDE, load_script
from viewer.site import site_server, write_site

EPILOG = """\
window controls: left-drag rotate · right-drag or shift+drag pan · scroll zoom · R reset ·
1/2/3 RGB/depth/opacity · +/- render resolution · S screenshot · Esc/Q quit ·
K add the view as a keyframe · P play the keyframes' path · W write it as camera_path.json
(into --screenshot-dir)
(image models: drag pans, scroll zooms, R resets)

examples:
  nerf-view model.onnx                                     # window
  nerf-view model.onnx --headless --out frame.png --azimuth 30
  nerf-view model.onnx --headless --poses test.npz --out renders.npz
  nerf-view model.onnx --headless --turntable 60 --out orbit.gif
  nerf-view model.onnx --headless --camera-path camera_path.json --out video.mp4
  nerf-view model.onnx --headless --path spiral --seconds 6 --view rgb,depth --out s.mp4
  nerf-view model.onnx --headless --path interpolate --path-views 0,5,9 --out frames/
  nerf-view image.onnx --headless --out big.png --width 2048
"""


def _add_render_arguments(p) -> None:
    """How a model is evaluated: samples, chunking, skipping, precision, onnxruntime."""
    p.add_argument("--samples", type=positive_int,
                   help="samples per ray (default: the model's)")
    p.add_argument("--moving-samples", type=positive_int, metavar="N",
                   help="the window: samples per ray while the view moves (default: "
                        f"{MOVING_SHARE:g} × --samples or the model's, at least "
                        f"{MIN_MOVING_SAMPLES}; at most the still view's, which refines with "
                        "all of them)")
    p.add_argument("--chunk", type=positive_int, default=DEFAULT_CHUNK,
                   help=f"samples per onnxruntime call (default {DEFAULT_CHUNK})")
    p.add_argument("--block", type=positive_int, default=DEFAULT_BLOCK_SAMPLES,
                   help=f"samples per pipeline block (default {DEFAULT_BLOCK_SAMPLES})")
    p.add_argument("--early-stop", type=non_negative_float, default=None, metavar="T",
                   help="stop a ray once its transmittance < T (colour error < T); "
                        f"default: off headless (exact), {WINDOW_EARLY_STOP:g} in the window; "
                        "0 = off")
    p.add_argument("--bake", action=argparse.BooleanOptionalAction, default=None,
                   help="bake an occupancy grid once, cache it next to the model and skip "
                        "empty space: for a model without one (course NeRF: 64³, then its "
                        "occupied cells at 128³), or 2x finer inside the model's own (fast "
                        "field); default: on in the window, off headless (exact)")
    p.add_argument("--bake-threshold", type=positive_float, metavar="A",
                   help="baked cells count as occupied where some probe has σ·δ > A (≈ opacity "
                        f"per sample; default {DEFAULT_SIGMA_DELTA:g}, or {REFINE_SIGMA_DELTA:g} "
                        "when refining a model's own grid; 1e-4 keeps nearly all; higher is "
                        "faster and drops soft density: 0.2 takes the course Lego 400² frame "
                        "from ~16 to ~10 s)")
    p.add_argument("--int8", action="store_true",
                   help="quantise the network's matmuls to int8 when loading (opt-in: ~2x "
                        "faster for the course NeRF on a CPU with AVX-512/VNNI, ~1.2x with "
                        "AVX2 only; ~10%% for the fast field, whose grid lookups dominate; "
                        "image within 0.1 dB)")
    p.add_argument("--provider", default="cpu",
                   help="onnxruntime provider: cpu (default), cuda, ...")
    p.add_argument("--threads", type=positive_int,
                   help="onnxruntime threads (default: all cores)")


def view_list(text: str) -> tuple[str, ...]:
    """argparse type: one of VIEWS, or several joined by commas, each once."""
    views = tuple(v.strip() for v in text.split(","))
    bad = [v for v in views if v not in VIEWS]
    if bad or len(set(views)) != len(views):
        raise argparse.ArgumentTypeError(f"must be {', '.join(VIEWS)} or a comma list of them "
                                         f"(each once), got {text!r}")
    return views


def build_parser() -> argparse.ArgumentParser:
    p = OneLineArgumentParser(
        prog="nerf-view",
        description="Show a nerf-onnx model (scene or image) in an OpenGL window, or render it\n"
                    "headless. Needs OpenGL 4.3 with compute shaders (Mesa llvmpipe works).",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("model", type=Path, nargs="?",
                   help="model.onnx written by nerf-export (not with --serve)")
    p.add_argument("--headless", action="store_true",
                   help="render to --out without a window (EGL, no display needed)")
    p.add_argument("--out", type=Path,
                   help="headless output: frame .png; with --poses a .npz or a folder; "
                        "with --turntable a .gif or .mp4; with --camera-path/--path a .mp4, "
                        ".gif or a folder (numbered PNGs)")
    p.add_argument("--poses", type=Path, metavar="FILE.npz",
                   help="render every pose of a course-format .npz (PSNR when it has images)")
    p.add_argument("--turntable", type=positive_int, metavar="N",
                   help="an N-frame orbit at the training elevation")
    p.add_argument("--camera-path", type=Path, metavar="PATH.json",
                   help="render a nerfstudio camera_path.json or an instant-ngp base_cam.json "
                        "(poses in the training data's frame; README) to --out: .mp4, .gif or "
                        "a folder of PNGs")
    p.add_argument("--path", choices=GENERATED,
                   help="render a path made from the training cameras: orbit (their mean "
                        "distance and elevation), spiral, or interpolate (through them in "
                        "order)")
    p.add_argument("--path-views", type=int_list, metavar="I,J,...",
                   help="--path interpolate: these training views, in this order "
                        "(default: all)")
    p.add_argument("--fps", type=positive_float,
                   help=f"frames per second of --turntable, --path and instant-ngp paths "
                        f"(default {DEFAULT_FPS:g}; a nerfstudio camera_path.json has its own)")
    p.add_argument("--seconds", type=positive_float,
                   help=f"duration of --path and instant-ngp paths: round(fps × seconds) "
                        f"frames (default {DEFAULT_SECONDS:g})")
    p.add_argument("--ngp-scale", type=positive_float,
                   help="instant-ngp paths: the 'scale' of the transforms.json instant-ngp "
                        f"trained on (default {NGP_SCALE}, instant-ngp's)")
    p.add_argument("--ngp-offset", type=finite_float, nargs=3, metavar=("X", "Y", "Z"),
                   help="instant-ngp paths: its 'offset' (default "
                        f"{' '.join(f'{v:g}' for v in NGP_OFFSET)}, instant-ngp's)")
    p.add_argument("--width", type=positive_int,
                   help="render width (default: the model's; window: the window's; a "
                        "nerfstudio camera path: its render_width)")
    p.add_argument("--height", type=positive_int,
                   help="render height (one of width/height keeps the aspect ratio; default: "
                        "the model's; window: the window's; a nerfstudio camera path: its "
                        "render_height)")
    p.add_argument("--azimuth", type=finite_float, help="degrees about the up axis")
    p.add_argument("--elevation", type=finite_float, help="degrees above the horizon")
    p.add_argument("--radius", type=positive_float,
                   help="distance from the scene centre")
    p.add_argument("--view", type=view_list, default=("rgb",),
                   help="headless picture: rgb (default), depth or opacity; camera paths "
                        "take a list (rgb,depth,opacity: the first to --out, the others "
                        "beside it as <stem>_<view>)")
    _add_render_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    window = p.add_argument_group("window mode")
    window.add_argument("--script", type=Path, metavar="FILE.json",
                        help="scripted input (drags, keys, screenshots) for tests and demos")
    window.add_argument("--max-frames", type=positive_int,
                        help="quit after this many rendered frames")
    window.add_argument("--screenshot-dir", type=Path, default=Path("."),
                        help="where S saves screenshots and W writes the camera path "
                             "(camera_path-*.json; default: here)")
    web = p.add_argument_group("browser")
    web.add_argument("--web", type=Path, metavar="SITE_DIR",
                     help="write a static site that shows the model in a browser "
                          "(onnxruntime-web + WebGL2); open it with --serve")
    web.add_argument("--overwrite", action="store_true",
                     help="--web: replace the files of an existing site")
    web.add_argument("--serve", type=Path, metavar="SITE_DIR",
                     help="serve a --web site on localhost (COOP/COEP headers: WASM threads)")
    web.add_argument("--port", type=port_number, default=8000,
                     help="--serve: the port (0: any free one; default: 8000)")
    return p


def port_number(text: str) -> int:
    """A TCP port, 0 (any free one) to 65535."""
    port = int_at_least(0)(text)
    if port > 65535:
        raise argparse.ArgumentTypeError(f"must be at most 65535, got {port}")
    return port


def _web(args) -> int:
    """--web / --serve: the browser viewer (viewer/site.py); nothing else of the command runs."""
    if args.web:
        write_site(args.model, args.web, overwrite=args.overwrite)
        print(f"wrote {args.web}/: the page, {args.model.name} as model.onnx, scene.json and "
              f"onnxruntime-web; view it: nerf-view --serve {args.web}")
        return 0
    server = site_server(args.serve, args.port)
    host, port = server.server_address[:2]
    print(f"serving {args.serve} at http://{host}:{port}/ (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


def _check_path_options(args, parser) -> None:
    """Which options go together: one of --poses/--turntable/--camera-path/--path, and the
    options that only some of them take."""
    renders = [name for name, value in (("--poses", args.poses), ("--turntable", args.turntable),
                                        ("--camera-path", args.camera_path),
                                        ("--path", args.path)) if value]
    if len(renders) > 1:
        parser.error(f"{renders[0]} and {renders[1]} cannot be combined")
    path_given = bool(args.camera_path or args.path)
    if path_given:
        for name, value in (("--azimuth", args.azimuth), ("--elevation", args.elevation),
                            ("--radius", args.radius)):
            if value is not None:
                parser.error(f"{name} does not apply to {renders[0]}: a camera path has its "
                             "own cameras")
    if args.path_views and args.path != "interpolate":
        parser.error("--path-views applies to --path interpolate")
    if (args.ngp_scale or args.ngp_offset) and not args.camera_path:
        parser.error("--ngp-scale and --ngp-offset apply to --camera-path (instant-ngp paths)")
    if args.seconds and not path_given:
        parser.error("--seconds applies to --path and --camera-path")
    if args.fps and not (path_given or args.turntable):
        parser.error("--fps applies to --turntable, --path and --camera-path")
    if len(args.view) > 1 and not path_given:
        parser.error("several --view (a comma list) need --camera-path or --path")


def _check(args, parser) -> None:
    """Option combinations, before anything is opened."""
    _check_path_options(args, parser)
    path_given = bool(args.camera_path or args.path)
    if not args.headless:
        given = [name for name, value in (("--out", args.out), ("--poses", args.poses),
                                          ("--turntable", args.turntable),
                                          ("--camera-path", args.camera_path),
                                          ("--path", args.path)) if value]
        if given:
            parser.error(f"{given[0]} needs --headless")
        for name, value in (("--width", args.width), ("--height", args.height)):
            if value and value > MAX_WINDOW_SIDE:
                parser.error(f"{name} {value}: a window side is at most {MAX_WINDOW_SIDE} "
                             "pixels (render larger frames with --headless)")
        return
    if args.script or args.max_frames or args.moving_samples:
        parser.error("--script, --max-frames and --moving-samples apply to the window, not "
                     "--headless")
    if args.out is None:
        parser.error("--headless needs --out")
    suffix = args.out.suffix.lower()
    if args.turntable and suffix not in VIDEO_SUFFIXES:
        parser.error(f"--out for --turntable must end in .gif or .mp4, got {args.out}")
    if args.poses and suffix not in ("", ".npz") and not args.out.is_dir():
        parser.error(f"--out for --poses must be a .npz file or a folder, got {args.out}")
    if path_given and suffix not in VIDEO_SUFFIXES + ("",):
        parser.error(f"--out for a camera path must be .mp4, .gif or a folder, got {args.out}")
    if not (args.poses or args.turntable or path_given) and suffix not in IMAGE_SUFFIXES:
        parser.error(f"--out must be an image file ({', '.join(IMAGE_SUFFIXES)}), "
                     f"got {args.out}")
    # what the writer at the end would refuse, refused before the model loads and renders
    if args.turntable:
        check_video_output(args.out)
    elif not (args.poses or path_given) or suffix == ".npz":
        check_writable(args.out)


def _settings(args, window: bool) -> RenderSettings:
    """The RenderSettings of the options given; what is not given keeps the mode's default
    (RenderSettings for headless, RenderSettings.for_window for the window)."""
    if args.early_stop is not None and not 0 <= args.early_stop < 1:
        raise UserError(f"--early-stop must be in [0, 1), got {args.early_stop}")
    if args.samples and args.samples > args.block:
        raise UserError(f"--samples {args.samples}: one ray must fit in a block of --block "
                        f"{args.block} samples")
    if args.moving_samples and args.moving_samples > args.block:
        raise UserError(f"--moving-samples {args.moving_samples}: one ray must fit in a block "
                        f"of --block {args.block} samples")
    given = {"chunk": args.chunk, "samples": args.samples, "block_samples": args.block,
             "bake_threshold": args.bake_threshold, "moving_samples": args.moving_samples}
    if args.early_stop is not None:
        given["early_stop"] = args.early_stop or None  # 0 = off
    if args.bake is not None:
        given["bake"] = args.bake
    return RenderSettings.for_window(**given) if window else RenderSettings(**given)


def _camera_path(args, model, path_file):
    """The CameraPath of --camera-path (read already: path_file) or --path, at its size or
    --width/--height."""
    if path_file is not None:
        path = path_cameras(path_file, model.metadata, args.fps, args.seconds,
                            args.ngp_scale or NGP_SCALE, args.ngp_offset or NGP_OFFSET)
    else:
        path = generated_path(model.metadata, args.path, args.fps, args.seconds, args.path_views)
    return path.resized(args.height, args.width)


def _headless(args, model, poses: dict | None, path_file=None) -> None:
    if model.is_image:
        if args.poses or args.turntable or args.camera_path or args.path:
            raise UserError(f"{args.model}: an image model has no cameras; --poses, "
                            "--turntable, --camera-path and --path need a scene model")
        headless.render_image_file(model, args.out, args.width, args.height, args.chunk)
        return
    settings = _settings(args, window=False)
    if args.poses:
        headless.render_poses(model, poses, args.out, args.width, args.height, settings,
                              progress=not args.quiet)
    elif args.turntable:
        headless.render_turntable(model, args.turntable, args.out, args.width, args.height,
                                  args.azimuth, args.elevation, args.radius, args.view[0],
                                  args.fps or DEFAULT_FPS, settings, progress=not args.quiet)
    elif args.camera_path or args.path:
        headless.render_camera_path(model, _camera_path(args, model, path_file), args.out,
                                    args.view, settings, progress=not args.quiet)
    else:
        headless.render_view_file(model, args.out, args.width, args.height, args.azimuth,
                                  args.elevation, args.radius, args.view[0], settings)


MIN_RADIUS_FRACTION = 1e-6
"""The closest --radius, as a fraction of the scene's radius: nearer, the camera sits on the
orbit's centre in float64 and has no direction to look in."""


def _check_radius(radius: float, scene_radius: float) -> None:
    least = MIN_RADIUS_FRACTION * scene_radius
    if radius < least:
        raise UserError(f"--radius {radius:g}: the camera would sit on the scene centre; give "
                        f"at least {least:.3g} ({MIN_RADIUS_FRACTION:g} of the scene radius "
                        f"{scene_radius:.3g})")


def _quiet_onnxruntime() -> None:
    """onnxruntime logs failed kernels to stderr itself (coloured, multi-line); the viewer
    reports them (window title, one-line errors), so only its fatal messages stay."""
    try:  # here, not at the top: onnxruntime is the slowest import (`--help` stays fast)
        import onnxruntime
    except ImportError:
        return  # open_model says what is missing
    onnxruntime.set_default_logger_severity(4)


@cli_entry
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.serve and (args.model or args.web):
        parser.error("--serve SITE_DIR serves a written site: give no model and no --web")
    if args.serve or args.web:
        if args.web and args.model is None:
            parser.error("--web needs the model: nerf-view MODEL.onnx --web SITE_DIR")
        return _web(args)
    if args.model is None:
        parser.error("the model is required (nerf-view MODEL.onnx ...)")
    _check(args, parser)
    poses = None
    if args.poses:
        poses = read_poses_file(args.poses)  # a broken file fails before the model loads
    path_file = None
    if args.camera_path:  # a broken file, or options it does not take, fail before the model
        path_file = read_path_file(args.camera_path)
        check_path_file_options(path_file, args.fps, args.seconds,
                                args.ngp_scale is not None or args.ngp_offset is not None)
    if args.headless and (args.camera_path or args.path):
        check_path_outputs(args.out, args.view)  # after the file's checks: nothing made before
    script = load_script(args.script) if args.script else None  # so does a broken script
    _quiet_onnxruntime()
    try:
        model = open_model(args.model, provider=args.provider, threads=args.threads,
                           precision="int8" if args.int8 else "fp32")
    except ValueError as error:
        raise UserError(str(error)) from None
    if model.is_image:
        scene_only = [name for name, value in (
            ("--azimuth", args.azimuth), ("--elevation", args.elevation),
            ("--radius", args.radius), ("--samples", args.samples),
            ("--moving-samples", args.moving_samples), ("--view", args.view != ("rgb",)))
            if value is not None and value is not False]
        if scene_only:
            raise UserError(f"{args.model}: {scene_only[0]} applies to scene models; "
                            "this is an image model")
    elif args.radius is not None:
        _check_radius(args.radius, float(model.metadata["scene_radius"]))
    if args.headless:
        _headless(args, model, poses, path_file)
        return 0
    # here, not at the top: glfw (loading libglfw) is the slowest import of the window, which
    # --headless and --help do not need (python -X importtime)
    from viewer.app import AppOptions, run_app

    if not model.is_image:  # one block holds at least one whole ray
        still = args.samples or int(model.metadata["n_samples"])
        check_render_memory(1, 1, still, args.block, what="--samples")
        if args.moving_samples and args.moving_samples > still:
            raise UserError(f"--moving-samples {args.moving_samples}: more than the still view's "
                            f"{still} samples a ray ("
                            + (f"--samples {still}" if args.samples else "the model's")
                            + "); moving frames take fewer, to answer sooner")
    options = AppOptions(width=args.width, height=args.height, render=_settings(args, window=True),
                         screenshot_dir=args.screenshot_dir, max_frames=args.max_frames,
                         azimuth=args.azimuth, elevation=args.elevation, radius=args.radius)
    stats = run_app(model, options, script)
    print(f"nerf-view: {stats.frames} frames rendered; last title: {stats.title}")
    if stats.errors:  # they were shown in the title; repeat them where a log can see them
        print(f"nerf-view: {len(stats.errors)} error(s) shown, the last: {stats.errors[-1]}",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

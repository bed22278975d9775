"""nerf-export: checkpoint.pt -> model.onnx, optionally checked against torch; a coloured mesh or
point cloud of a scene model (checkpoint or model.onnx).

    nerf-export runs/lego/checkpoint.pt                 # writes runs/lego/model.onnx
    nerf-export checkpoint.pt -o viewer/lego.onnx --check
    nerf-export lego.onnx --mesh lego.ply               # marching cubes at 256³, vertex colours
    nerf-export lego.onnx --mesh lego.obj --resolution 384 --threshold 100
    nerf-export runs/lego/checkpoint.pt --points lego_points.ply --per-view 20000
"""

from __future__ import annotations

import contextlib
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from export.format.progress import progress_bar

from export import mesh, mesh_files, threshold, warped
from export.format.conventions import to_data_frame, view_intrinsics
from export.format.cli import (OneLineArgumentParser, int_at_least, non_negative_int,
                               positive_float, positive_int)
from export.format.errors import UserError, check_writable, cli_entry
from export.format.occupancy import OccupancyGrid
from export.format.runtime import DEFAULT_CHUNK, open_model, read_metadata, resolve_providers
from export.format.scene_model import UNBOUNDED_GEOMETRY_EXTENT, SceneModel
from viewer.headless import HeadlessRenderer
from viewer.rays import get_rays

EXIT_PARITY = 1
TRAIN_EXTRA = ("torch", "onnx", "onnxscript")
"""What exporting a checkpoint imports from the [train] extra (pyproject.toml): without one of
them the export is one line saying what to install, exit 2."""


def build_parser() -> OneLineArgumentParser:
    """nerf-export's options: exporting and --check here, --mesh and --points in
    `_add_geometry_arguments`."""
    parser = OneLineArgumentParser(
        prog="nerf-export",
        description="Export a nerf-onnx checkpoint to a self-contained ONNX file (weights "
                    "embedded, viewer metadata in metadata_props); or write the geometry of a "
                    "scene model (a checkpoint or an exported .onnx) as a coloured mesh "
                    "(--mesh) or point cloud (--points), in the world frame of its training "
                    "data.",
        epilog="Exit codes: 0 ok, 1 --check parity above tolerance, 2 bad input.",
    )
    parser.add_argument("checkpoint", type=Path, metavar="CHECKPOINT_OR_ONNX",
                        help="checkpoint.pt written by nerf-train; with --mesh/--points also a "
                             "model.onnx written by nerf-export")
    parser.add_argument("-o", "--output", type=Path, default=None,
                        help="ONNX file to write (default: model.onnx next to the checkpoint; "
                             "with --mesh/--points none is kept unless -o is given)")
    parser.add_argument("--opset", type=positive_int, default=None,
                        help="ONNX opset (default: the exporter's, 20 with torch 2.13; "
                             "18 and newer work, older ones only where onnx's version "
                             "converter succeeds; an opset that is not reached is an error)")
    parser.add_argument("--lookup", choices=("atlas", "3d"), default=None,
                        help="the fast field's grid lookup in the graph: atlas (default: 2D "
                             "lookups, ~25 %% faster in onnxruntime, its atlases ~2.5× the "
                             "file's size in memory once loaded) or 3d (one 3D GridSample a "
                             "level: for the browser viewer when the atlases would not fit)")
    parser.add_argument("--check", action="store_true",
                        help="run onnx.checker, then compare onnxruntime with torch on random "
                             "and real inputs (atol = rtol = 1e-5)")
    parser.add_argument("--chunk", type=positive_int, default=DEFAULT_CHUNK,
                        help="rows per onnxruntime call (--check, --mesh, --points)")
    parser.add_argument("--provider", default="cpu",
                        help="onnxruntime provider for --check, --mesh and --points: cpu "
                             "(default), cuda, ... (falls back to cpu with a warning if "
                             "unavailable)")
    _add_geometry_arguments(parser)
    return parser


def _add_geometry_arguments(parser: OneLineArgumentParser) -> None:
    """--mesh, --points and their options: a group of their own in --help."""
    geometry = parser.add_argument_group(
        "geometry", "Vertices and points are in the model's world frame, the frame of the data "
                    "file it was trained on (a Blender folder is loaded scaled by 1/3, see "
                    "README).")
    geometry.add_argument("--mesh", type=Path, metavar="OUT.ply|OUT.obj",
                          help="write a mesh: σ on a grid over --box (skipping the cells the "
                               "model's occupancy grid marks empty), marching cubes at "
                               "--threshold, vertex colours from the colour head looking along "
                               "the inward normal; binary PLY or OBJ, by the suffix")
    geometry.add_argument("--resolution", type=int_at_least(2), default=mesh.DEFAULT_RESOLUTION,
                          help="grid points along the box's longest side (cubic cells)")
    geometry.add_argument("--threshold", type=_threshold, default="auto",
                          metavar="auto|SIGMA",
                          help="iso-level of the density σ (per world unit; a forward "
                               "scene's per unit of NDC depth, an unbounded scene's per unit "
                               "of its sample spacing s, the world's inside the unit cube). "
                               "Default auto: "
                               "calibrated on the model, the σ whose surface's silhouette best "
                               f"matches the model's own renders (opacity > "
                               f"{threshold.SURFACE_OPACITY}) of {threshold.CALIBRATION_VIEWS} "
                               f"training views at ≤ {threshold.CALIBRATION_WIDTH} px (printed, "
                               "with that "
                               "IoU). Higher: a thinner, crisper surface, holes where the model "
                               "is faint; lower: a fatter one that picks up fog. The σ range "
                               "found is printed; bench/bench_mesh.py sweeps it against "
                               "held-out silhouettes. A forward or unbounded model (a capture, "
                               "opaque in every pixel) is calibrated on depth instead: see "
                               "--keep-unseen")
    geometry.add_argument("--box", type=mesh.parse_box, default=None,
                          metavar="auto|x0,y0,z0,x1,y1,z1",
                          help="region to mesh, and with --points the points to keep, in the "
                               "data file's frame (default auto: the occupancy grid's box when "
                               "the model has one, else scene_center ± scene_radius; a forward "
                               "scene's whole NDC frustum up to its last sample; an unbounded "
                               "scene's cube ±"
                               f"{UNBOUNDED_GEOMETRY_EXTENT:g} about its centre in the model's "
                               "frame, where the farthest camera is at 1)")
    geometry.add_argument("--min-component", type=non_negative_int, default=None, metavar="N",
                          help="drop floaters: connected blobs of fewer than N grid points above "
                               "the threshold (default: "
                               f"{mesh.DEFAULT_MIN_COMPONENT_AT_256} at resolution 256, the same "
                               "volume at other resolutions; 0 keeps everything)")
    geometry.add_argument("--keep-unseen", action="store_true",
                          help="a forward or unbounded model (a capture): keep the faces no "
                               "training view sees. By default a face goes when every training "
                               "view (its rays at ≤ "
                               f"{warped.CARVE_WIDTH} px through the σ grid) shows its vertices "
                               "behind the surface its rays meet first, or not at all (fog "
                               "behind a wall, beyond the room, a surface's back); and the auto "
                               "threshold is "
                               "the σ the most of those rays meet first where they turn opaque "
                               "(every pixel of a capture is opaque: its silhouettes say "
                               "nothing)")
    geometry.add_argument("--points", type=Path, metavar="OUT.ply",
                          help="write a coloured point cloud (binary PLY): the expected depth "
                               "of every training view (metadata poses and intrinsics) where "
                               f"the rendered opacity > {mesh.POINT_MIN_OPACITY} (needs OpenGL "
                               "4.3, as nerf-view --headless)")
    geometry.add_argument("--per-view", type=positive_int, default=None, metavar="N",
                          help="at most N points per view, drawn at random (seed 0) from its "
                               "rays that hit (default: all of them)")


@cli_entry
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    geometry = args.mesh is not None or args.points is not None
    if args.mesh is not None:
        mesh.require_scikit_image()
        _check_output(args.mesh, mesh_files.MESH_SUFFIXES, "--mesh")
    if args.points is not None:
        _check_output(args.points, (".ply",), "--points")
    if args.check or geometry:  # a bad --provider fails before the export, not after it
        with warnings.catch_warnings():  # "not available here" is warned once, when used
            warnings.simplefilter("ignore", RuntimeWarning)
            resolve_providers(args.provider)
    if args.checkpoint.suffix.lower() == ".onnx":
        if not geometry:
            raise UserError(f"{args.checkpoint}: already an ONNX model; give --mesh or --points "
                            "to write its geometry (or a checkpoint.pt to export)")
        if args.output is not None or args.check or args.opset is not None:
            raise UserError(f"{args.checkpoint}: -o, --opset and --check apply to a checkpoint, "
                            "not to an .onnx input")
        return _geometry(args, args.checkpoint)
    with contextlib.ExitStack() as stack:
        output = args.output or args.checkpoint.parent / "model.onnx"
        if geometry and args.output is None:  # the model is only a means to the geometry
            folder = stack.enter_context(tempfile.TemporaryDirectory(prefix="nerf-export-"))
            output = Path(folder) / "model.onnx"
        if args.checkpoint.is_file():  # else the exporter names the missing input first
            check_writable(output)  # a folder or a read-only place fails before the export
        code = _export(args, output, quiet=geometry and args.output is None)
        if code != 0 or not geometry:
            return code
        return _geometry(args, output)


def _export(args, output: Path, quiet: bool) -> int:
    # torch is imported here, not at module level: it costs ~2 s, and `nerf-export --help`
    # (and a bad argument, and --mesh on an .onnx) should answer at once; and the viewer's
    # plain install, which has no torch, still runs --help, --mesh and --points on an .onnx
    try:
        from export import onnx_export, parity
    except ModuleNotFoundError as error:
        if error.name not in TRAIN_EXTRA:
            raise
        raise UserError(f"{error.name} is not installed: exporting a checkpoint needs the "
                        'training extra, pip install "nerf-onnx[train]" (in a clone: pip '
                        'install ".[train]")') from None

    start = time.perf_counter()
    onnx_export.export_checkpoint(args.checkpoint, output, args.opset, args.lookup)
    seconds = time.perf_counter() - start
    if not quiet:
        metadata = read_metadata(output)
        size_mb = output.stat().st_size / 1e6
        print(f"wrote {output} ({size_mb:.1f} MB, kind {metadata['kind']}, opset "
              f"{metadata['opset']}) in {seconds:.1f} s")
    if not args.check:
        return 0
    model = onnx_export.build_model(onnx_export.load_checkpoint(args.checkpoint), args.checkpoint)
    model = onnx_export.set_lookup(model, args.lookup, str(args.checkpoint))  # torch's, alike
    return _check(parity, model, output, args.chunk, args.provider)


def _check_output(path: Path, suffixes: tuple[str, ...], option: str) -> None:
    """Fail before minutes of work, not after: the suffix is known and the folder writable."""
    if path.suffix.lower() not in suffixes:
        raise UserError(f"{path}: {option} writes {' or '.join(suffixes)} files, not "
                        f"{path.suffix or 'a name without suffix'}")
    check_writable(path)


def _geometry(args, model_path: Path) -> int:
    source = str(args.checkpoint)
    model = open_model(model_path, provider=args.provider)
    mesh.require_scene(model.metadata, source)
    if args.mesh is not None:
        _write_mesh(args, model, source)
    if args.points is not None:
        _write_points(args, model)
    return 0


def _write_mesh(args, model, source: str) -> None:
    start = time.perf_counter()
    occupancy = OccupancyGrid.from_metadata(model.metadata, source)
    frame = model.metadata["data_from_world"]
    scene_model = SceneModel.from_dict(model.metadata.get("scene_model"), source)
    world_box = mesh.box_from_data_frame(args.box, frame) if args.box else None
    if world_box is None:
        box = mesh.scene_box(model.metadata, occupancy, source)
    else:
        box = mesh.warped_box(world_box, scene_model) if scene_model.warped else world_box
    min_component = (mesh.default_min_component(args.resolution) if args.min_component is None
                     else args.min_component)

    infer = grid_infer(model, scene_model, world_box, args.chunk)
    bars = []  # made at the first call, when the number of points to evaluate is known

    def progress(done: int, total: int) -> None:
        if not bars:
            bars.append(progress_bar(total=total, desc="σ grid", unit="pt", unit_scale=True,
                             disable=None))  # None: shown on a terminal only
        bars[0].update(done - bars[0].n)

    try:
        grid = mesh.evaluate_sigma(infer, box, args.resolution, occupancy, args.chunk, progress)
    finally:
        for bar in bars:
            bar.close()
    seconds = time.perf_counter() - start
    skipped = " (the rest: empty in the occupancy grid)" if occupancy is not None else ""
    space = "" if not scene_model.warped else f" of the {scene_model.kind} scene's warped space"
    print(f"σ on {'×'.join(map(str, grid.shape))} points over box {box}{space}: "
          f"{grid.evaluated:,} evaluated{skipped} in {seconds:.1f} s, σ from "
          f"{grid.sigma.min():.3g} to {grid.sigma.max():.3g}")
    views = depth_views(model.metadata, grid) if scene_model.warped else []
    sigma, auto = args.threshold, ""
    if sigma is None and views:
        calibration = calibrate_on_depth_views(model.metadata, grid, views)
        sigma = calibration.threshold
        auto = (f" (auto: {100 * calibration.agreement:.1f} % of the training views' rays meet "
                f"it first within {threshold.DEPTH_TOLERANCE_CELLS:g} grid spacings of where "
                "they turn opaque)")
    elif sigma is None:
        calibration = calibrate_on_training_views(model, grid)
        sigma = calibration.threshold
        auto = (f" (auto: its surface covers the model's own silhouettes of "
                f"{threshold.CALIBRATION_VIEWS} training views with IoU {calibration.iou:.3f})")
    if scene_model.warped:
        result, dropped = warped.extract_mesh(infer, grid, sigma, scene_model, min_component,
                                              args.chunk)
    else:
        result, dropped = mesh.extract_mesh(infer, grid, sigma, min_component, args.chunk)
    if views and not args.keep_unseen:
        result = _drop_unseen(result, model.metadata, views, grid, sigma, source)
    mesh_files.write_mesh(args.mesh, mesh.in_data_frame(result, frame))
    size_mb = args.mesh.stat().st_size / 1e6
    print(f"threshold σ = {sigma:.4g}{auto}: {len(result.vertices):,} vertices, "
          f"{len(result.faces):,} faces, {dropped} floater(s) under {min_component} points "
          f"dropped -> {args.mesh} ({size_mb:.1f} MB) in {time.perf_counter() - start:.1f} s")


def grid_infer(model, scene_model: SceneModel, world_box: mesh.Box | None, chunk: int):
    """The σ grid's infer(points, directions): the model's, and for a warped scene model σ per
    unit of its sample spacing (`SceneModel.sample_density`), 0 beyond the end of its space
    and, given a --box, outside it (the warped box's corners lie outside the asked one)."""
    def infer(points, directions):
        rgb, sigma = model.run(points, directions, chunk=chunk)
        if not scene_model.warped:
            return rgb, sigma
        sigma = scene_model.sample_density(points, np.reshape(sigma, -1))
        keep = warped.in_warped_space(scene_model, points)
        if world_box is not None:
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                world = scene_model.unwarp_points(np.where(keep[:, None], points, 0.0))
            keep &= mesh.inside_box(world, world_box)
        return rgb, np.where(keep, sigma, 0.0).astype(np.float32)
    return infer


def _drop_unseen(result: mesh.Mesh, metadata: dict, views: list[warped.DepthView],
                 grid: mesh.SigmaGrid, sigma: float, source: str) -> mesh.Mesh:
    """A capture's mesh without the faces no training view sees (`warped.seen_by_views`),
    said in a line; UserError when none is left."""
    faces = len(result.faces)
    scene_model = SceneModel.from_dict(metadata.get("scene_model"))
    seen = warped.seen_by_views(scene_model.warp_points(result.vertices), scene_model, views,
                                grid, sigma, float(metadata["near"]), float(metadata["far"]))
    result, unseen = warped.drop_unseen_faces(result, seen)
    if len(result.faces) == 0:
        raise UserError(f"{source}: none of the {faces:,} faces of the surface at σ = "
                        f"{sigma:.4g} is seen by the {len(views)} training views (all behind "
                        "others, or outside them): nothing to write; --keep-unseen keeps them")
    print(f"{unseen:,} of {faces:,} faces that none of the {len(views)} training views sees "
          "(behind the surfaces they show, or outside them) dropped (--keep-unseen keeps them)")
    return result


def _threshold(text: str) -> float | None:
    """argparse type for --threshold: "auto" (None: calibrated) or a positive σ."""
    return None if text.strip().lower() == "auto" else positive_float(text)


def _training_camera(metadata: dict, width: int) -> tuple[int, int, np.ndarray]:
    """(h, w, K) of the training camera at most `width` wide (the aspect kept)."""
    H, W = int(metadata["height"]), int(metadata["width"])
    w = min(W, width)
    h = max(1, round(H * w / W))
    return h, w, view_intrinsics(np.asarray(metadata["intrinsics"], np.float64), (H, W), (h, w))


def depth_views(metadata: dict, grid: mesh.SigmaGrid) -> list[warped.DepthView]:
    """Every training view of a warped scene model at most warped.CARVE_WIDTH wide, each pixel's
    depth where its ray turns opaque in the σ grid (`threshold.grid_surface_depths`): what
    `warped.seen_by_views` and `calibrate_on_depth_views` look through."""
    h, w, K = _training_camera(metadata, warped.CARVE_WIDTH)
    scene_model = SceneModel.from_dict(metadata.get("scene_model"))
    views = []
    for pose in progress_bar(metadata["poses"], desc="depth views", unit="view", disable=None):
        origins, directions = get_rays(h, w, K, pose)
        depth = threshold.grid_surface_depths(grid, origins, directions,
                                              float(metadata["near"]), float(metadata["far"]),
                                              scene_model)
        views.append(warped.DepthView(np.asarray(pose, np.float64), K, depth.reshape(h, w)))
    return views


def calibrate_on_depth_views(metadata: dict, grid: mesh.SigmaGrid,
                             views: list[warped.DepthView]) -> threshold.DepthCalibration:
    """`threshold.calibrate_on_depth` on at most DEPTH_CALIBRATION_RAYS of the views' rays
    that turn opaque, drawn at random (seed 0)."""
    origins, directions, depths = [], [], []
    for view in views:
        h, w = view.depth.shape
        o, d = get_rays(h, w, view.K, view.pose)
        opaque = np.isfinite(view.depth).reshape(-1)
        origins.append(o.reshape(-1, 3)[opaque])
        directions.append(d.reshape(-1, 3)[opaque])
        depths.append(view.depth.reshape(-1)[opaque])
    origins, directions, depths = (np.concatenate(a) for a in (origins, directions, depths))
    if len(depths) == 0:
        raise UserError(f"--threshold auto: no ray of the model's {len(views)} training views "
                        f"turns {100 * threshold.SURFACE_OPACITY:g} % opaque in its σ grid: "
                        "nothing to calibrate against; give --threshold SIGMA")
    if len(depths) > threshold.DEPTH_CALIBRATION_RAYS:
        pick = np.random.default_rng(0).choice(len(depths), threshold.DEPTH_CALIBRATION_RAYS,
                                               replace=False)
        origins, directions, depths = origins[pick], directions[pick], depths[pick]
    return threshold.calibrate_on_depth(grid, origins, directions, depths,
                                        float(metadata["near"]), float(metadata["far"]),
                                        SceneModel.from_dict(metadata.get("scene_model")))


def calibrate_on_training_views(model, grid: mesh.SigmaGrid) -> threshold.Calibration:
    """`threshold.calibrate_threshold` against the model's own silhouettes (opacity >
    SURFACE_OPACITY) of CALIBRATION_VIEWS evenly spread training views, rendered headless at
    most CALIBRATION_WIDTH wide."""
    metadata = model.metadata
    h, w, K = _training_camera(metadata, threshold.CALIBRATION_WIDTH)
    poses = np.asarray(metadata["poses"], np.float64)
    views = np.unique(np.linspace(0, len(poses) - 1, threshold.CALIBRATION_VIEWS).round()
                      .astype(int))
    scene_model = SceneModel.from_dict(metadata.get("scene_model"))
    ray_sigma, silhouette = [], []
    with HeadlessRenderer(model) as renderer:
        for pose in poses[views]:
            frame = renderer.render(pose, h, w, K)
            origins, directions = get_rays(h, w, K, pose)
            ray_sigma.append(threshold.ray_max_sigma(grid, origins, directions,
                                                     float(metadata["near"]),
                                                     float(metadata["far"]), scene_model))
            silhouette.append(frame.opacity.reshape(-1) > threshold.SURFACE_OPACITY)
    return threshold.calibrate_threshold(np.concatenate(ray_sigma), np.concatenate(silhouette))


def _write_points(args, model) -> None:
    metadata = model.metadata
    H, W = int(metadata["height"]), int(metadata["width"])
    K = np.asarray(metadata["intrinsics"], np.float64)
    scene_model = SceneModel.from_dict(metadata.get("scene_model"))
    rng = np.random.default_rng(0)
    points, colors, outside = [], [], 0
    with HeadlessRenderer(model) as renderer:
        for pose in progress_bar(metadata["poses"], desc="views", unit="view", disable=None):
            frame = renderer.render(pose, H, W, K)
            origins, directions = get_rays(H, W, K, pose)
            view_points, view_colors = mesh.depth_points(origins, directions, frame.depth,
                                                         frame.opacity, frame.rgb,
                                                         scene_model=scene_model)
            keep = _in_points_box(args.box, metadata, view_points)
            outside += int((~keep).sum())
            view_points, view_colors = view_points[keep], view_colors[keep]
            if args.per_view is not None and len(view_points) > args.per_view:
                pick = rng.choice(len(view_points), args.per_view, replace=False)
                view_points, view_colors = view_points[pick], view_colors[pick]
            points.append(view_points)
            colors.append(view_colors)
    points, colors = np.concatenate(points), np.concatenate(colors)
    if len(points) == 0:
        beyond = f" inside --box {args.box}" if args.box else ""
        raise UserError(f"{args.checkpoint}: no ray of the {len(metadata['poses'])} training "
                        f"views has opacity > {mesh.POINT_MIN_OPACITY}{beyond}: no points to "
                        "write")
    mesh_files.write_points(args.points, to_data_frame(points, metadata["data_from_world"]), colors)
    print(f"{len(points):,} points from {len(metadata['poses'])} views (opacity > "
          f"{mesh.POINT_MIN_OPACITY}) -> {args.points} ({args.points.stat().st_size / 1e6:.1f} MB)")
    if outside:
        default = mesh.default_points_box(metadata)
        where = (f"--box {args.box}" if args.box else
                 f"the cube ±{default.upper[0]:g} about the unbounded scene's centre (the "
                 "farthest camera at 1; --box to choose, in the data's frame)")
        print(f"{outside:,} points outside {where} left out")


def _in_points_box(box, metadata: dict, points: np.ndarray) -> np.ndarray:
    """[n] bool: the model-frame points `--points` keeps: inside --box (the data file's frame)
    when given, else inside `mesh.default_points_box` (all of them for most models)."""
    if box is not None:
        return mesh.inside_box(to_data_frame(points, metadata["data_from_world"]), box)
    default = mesh.default_points_box(metadata)
    return np.ones(len(points), bool) if default is None else mesh.inside_box(points, default)


def _check(parity, model, output: Path, chunk: int, provider: str) -> int:
    try:
        parity.check_model_file(output)
    except Exception as error:  # onnx's ValidationError / InferenceError
        print(f"onnx.checker: FAILED ({str(error).splitlines()[0][:160]})")
        return EXIT_PARITY
    print("onnx.checker: ok")
    onnx_model = open_model(output, provider=provider)
    rows = parity.check_parity(model, onnx_model, chunk=chunk)
    print(f"parity vs torch (chunk {chunk}, {onnx_model.providers[0]}, "
          f"atol {parity.PARITY_ATOL:g}, rtol {parity.PARITY_RTOL:g}):")
    print("| inputs | n | output | max abs diff | within tolerance | torch repeat diff |")
    print("| --- | ---: | --- | ---: | --- | ---: |")
    for row in rows:
        print(f"| {row.inputs} | {row.n} | {row.output} | {row.max_abs_diff:.2e} | "
              f"{'yes' if row.ok else 'NO'} | {row.torch_repeat_diff:.1e} |")
    unstable = max(row.torch_repeat_diff for row in rows)
    if unstable > parity.PARITY_ATOL:
        print(f"note: torch's own output changed by {unstable:.1e} between two identical calls: "
              "the reference is unstable on this machine, not necessarily the export")
    if all(row.ok for row in rows):
        print("parity: ok")
        return 0
    print("parity: FAILED")
    return EXIT_PARITY

"""`nerf-export --mesh` on a trained scene model: time of the mesh, silhouette IoU against held-out
masks, and Chamfer distance against depth-derived point clouds.

    python bench/bench_mesh.py lego.onnx --data ../shared/data/lego_blender_200 \\
        [--resolution 256] [--thresholds auto,ln2,20,100] [--out lego.ply] [--preview lego.png]
    python bench/bench_mesh.py demo_out/model.onnx --data procedural     # the built-in scene

Mesh: `export.mesh` as the CLI runs it (σ grid through onnxruntime skipping the occupancy
grid's empty cells, floaters dropped, marching cubes, vertex colours), timed stage by stage at
the first threshold; the other thresholds reuse the σ grid (surface only).

Held-out views: `--data FOLDER` reads FOLDER/transforms_test.json with `train.data.load_blender`
(poses in the model's frame: OpenGL -> OpenCV axes, translations × 1/3, the loader's default)
and the alpha channel of each PNG (mask: alpha > 0.5); `--data procedural` traces `--views`
views of the built-in scene (cameras off the training spiral) and takes the traced opacity > 0.5.

Per threshold and view, the mesh is rasterised (moderngl, pixel centres at integers as
everywhere in the project) into coverage and camera z:
- silhouette IoU = |mesh ∩ mask| / |mesh ∪ mask| (mean and worst view);
- Chamfer distance (symmetric mean of nearest-neighbour distances, world units and % of the
  scene radius) between the mesh's visible surface (its depth buffer turned into points) and
  the model's own expected depth on the same views (rays with opacity > 0.5, the `--points`
  cloud); on the procedural scene also against the traced depth (pixels fully covered).
On the procedural scene a last row meshes the traced solid itself on the same grid (a perfect
field: the ceiling at this resolution). Prints the machine, the timings and one table row per
threshold.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from PIL import Image  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402  (scikit-image's dependency)

from bench.common import machine, show_defaults, table  # noqa: E402
from export import mesh, mesh_files  # noqa: E402
from export.cli import calibrate_on_training_views  # noqa: E402
from export.format.errors import UserError  # noqa: E402
from export.format.occupancy import OccupancyGrid  # noqa: E402
from export.format.runtime import open_model  # noqa: E402
from export.threshold import CALIBRATION_VIEWS, default_threshold  # noqa: E402
from viewer.gl import create_context  # noqa: E402
from viewer.headless import HeadlessRenderer, write_png  # noqa: E402
from viewer.rays import get_rays  # noqa: E402

VERTEX_SHADER = """#version 330
uniform mat3 world_to_camera;
uniform vec3 camera_offset;
uniform vec4 fxfycxcy;  // the project's K: pixel centres at integer (u, v)
uniform vec2 size;      // W, H
uniform vec2 near_far;
in vec3 in_position;
in vec3 in_color;
out vec3 v_color;
out float v_depth;
void main() {
    vec3 c = world_to_camera * in_position + camera_offset;  // OpenCV camera axes
    // pixel u = fx·x/z + cx covers [u − ½, u + ½): x_ndc = (u + ½)·2/W − 1, times w = z
    float x = (fxfycxcy.x * c.x + (fxfycxcy.z + 0.5) * c.z) * 2.0 / size.x - c.z;
    float y = (fxfycxcy.y * c.y + (fxfycxcy.w + 0.5) * c.z) * 2.0 / size.y - c.z;
    float n = near_far.x, f = near_far.y;
    gl_Position = vec4(x, -y, (c.z * (f + n) - 2.0 * f * n) / (f - n), c.z);  // rows go down
    v_color = in_color;
    v_depth = c.z;
}
"""
FRAGMENT_SHADER = """#version 330
in vec3 v_color;
in float v_depth;
out vec4 color_depth;
void main() { color_depth = vec4(v_color, v_depth); }
"""


class MeshRasteriser:
    """Rasterise a mesh from a camera: [H, W, 4] float32 (vertex colour, camera z; z = 0 where
    nothing is drawn). One EGL context, one framebuffer per size."""

    def __init__(self, near: float, far: float):
        self.ctx = create_context(require=430)
        self.program = self.ctx.program(vertex_shader=VERTEX_SHADER,
                                        fragment_shader=FRAGMENT_SHADER)
        self.near_far = (near, far)
        self.vao = None
        self.fbos = {}

    def set_mesh(self, result: mesh.Mesh) -> None:
        if self.vao is not None:
            self.vao.release()
        data = np.concatenate((result.vertices, result.colors), axis=1).astype("f4")
        vbo = self.ctx.buffer(data.tobytes())
        ibo = self.ctx.buffer(result.faces.astype("i4").tobytes())
        self.vao = self.ctx.vertex_array(self.program, [(vbo, "3f 3f", "in_position", "in_color")],
                                         index_buffer=ibo, index_element_size=4)

    def render(self, pose, K, H: int, W: int) -> np.ndarray:
        if (H, W) not in self.fbos:
            self.fbos[(H, W)] = self.ctx.framebuffer(
                color_attachments=[self.ctx.texture((W, H), 4, dtype="f4")],
                depth_attachment=self.ctx.depth_texture((W, H)))
        fbo = self.fbos[(H, W)]
        pose = np.asarray(pose, np.float64)
        rotation = pose[:3, :3].T
        self.program["world_to_camera"].write(rotation.T.astype("f4").tobytes())  # column-major
        self.program["camera_offset"].value = tuple(-rotation @ pose[:3, 3])
        self.program["fxfycxcy"].value = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        self.program["size"].value = (W, H)
        self.program["near_far"].value = self.near_far
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.ctx.disable(self.ctx.CULL_FACE)
        self.vao.render()
        image = np.frombuffer(fbo.read(components=4, dtype="f4"), np.float32)
        return image.reshape(H, W, 4)[::-1].copy()  # GL's rows go up

    def close(self) -> None:
        self.ctx.release()


def blender_views(folder: Path, limit: int | None):
    """(poses [N, 4, 4], K [3, 3], masks [N, H, W] bool, None) of FOLDER's test split."""
    from train.data import load_blender

    transforms = folder / "transforms_test.json"
    scene = load_blender(transforms)
    frames = json.loads(transforms.read_text())["frames"]
    masks = []
    for frame in frames[:limit]:
        png = folder / (frame["file_path"].removeprefix("./") + ".png")
        masks.append(np.asarray(Image.open(png).convert("RGBA"))[..., 3] > 127)
    return scene.poses[:limit], np.asarray(scene.intrinsics, np.float64), np.stack(masks), None


def procedural_views(views: int, size: int):
    """(poses, K, masks, truth points) of `views` traced views of the built-in scene."""
    from train.procedural import procedural_intrinsics, procedural_poses, render_procedural

    poses = procedural_poses(views, seed=12345).astype(np.float32)  # not the training spiral
    K = procedural_intrinsics(size)
    truth = render_procedural(poses, K, size, size)
    points = []
    for pose, depth, opacity in zip(poses, truth.depth, truth.opacity):
        origins, directions = get_rays(size, size, K, pose)
        full = opacity >= 1.0  # every subsample hit: no averaged depth across an edge
        points.append(origins[full] + depth[full][:, None] * directions[full])
    return poses, K, truth.opacity > 0.5, np.concatenate(points)


def truth_surface(box: mesh.Box, resolution: int):
    """The procedural scene's solid (`procedural_occupancy`) meshed like a model with σ = 1 inside
    on the same grid: what a perfect field would give, the ceiling of the table."""
    from train.procedural import procedural_occupancy

    axes, spacing = mesh.grid_axes(box, resolution)
    inside = np.stack([procedural_occupancy(np.stack(np.meshgrid(
        axes[0][i:i + 1], axes[1], axes[2], indexing="ij"), -1))[0]
        for i in range(len(axes[0]))])
    grid = mesh.SigmaGrid(inside.astype(np.float32), box.lower, spacing, inside.size)
    return mesh.extract_surface(grid, 0.5)


def model_depth_points(model, poses, K, H: int, W: int) -> np.ndarray:
    """The `--points` cloud of `poses`: expected depth where opacity > 0.5."""
    clouds = []
    with HeadlessRenderer(model) as renderer:
        for pose in poses:
            frame = renderer.render(pose, H, W, K)
            origins, directions = get_rays(H, W, K, pose)
            clouds.append(mesh.depth_points(origins, directions, frame.depth, frame.opacity,
                                            frame.rgb)[0])
    return np.concatenate(clouds)


def chamfer(a: np.ndarray, b: np.ndarray, limit: int = 300_000) -> float:
    """Symmetric mean nearest-neighbour distance between point sets [n, 3] and [m, 3]
    (each subsampled to `limit` points, seed 0)."""
    rng = np.random.default_rng(0)
    a = a[rng.choice(len(a), limit, replace=False)] if len(a) > limit else a
    b = b[rng.choice(len(b), limit, replace=False)] if len(b) > limit else b
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def parse_thresholds(text: str) -> list[str | float]:
    """"auto" (nerf-export's default: calibrated), "ln2" (`default_threshold`) or σ."""
    return [v.strip() if v.strip() in ("auto", "ln2") else float(v) for v in text.split(",")]


def timed_mesh(model, box, resolution: int, occupancy, threshold: str | float,
               min_component: int):
    """(σ grid, the coloured mesh, its floaters dropped, one line of stage timings, the
    threshold used): what `nerf-export --mesh` does, stage by stage."""
    start = time.perf_counter()
    grid = mesh.evaluate_sigma(model.run, box, resolution, occupancy)
    grid_s = time.perf_counter() - start
    calibrate_s = 0.0
    if threshold == "auto":
        start = time.perf_counter()
        calibration = calibrate_on_training_views(model, grid)
        threshold, calibrate_s = calibration.threshold, time.perf_counter() - start
        print(f"- auto threshold σ = {threshold:.4g}: IoU {calibration.iou:.4f} against the "
              f"model's own silhouettes of {CALIBRATION_VIEWS} training views, "
              f"{calibrate_s:.1f} s")
    elif threshold == "ln2":
        threshold = default_threshold(model.metadata)
    start = time.perf_counter()
    vertices, faces, normals, dropped = mesh.extract_surface(grid, threshold, min_component)
    surface_s = time.perf_counter() - start
    start = time.perf_counter()
    result = mesh.Mesh(vertices, faces, normals, mesh.vertex_colors(model.run, vertices, normals))
    color_s = time.perf_counter() - start
    line = (f"- mesh at {'×'.join(map(str, grid.shape))} (resolution {resolution}), threshold "
            f"σ = {threshold:.4g}: σ grid {grid_s:.1f} s ({grid.evaluated:,} points), threshold "
            f"{calibrate_s:.1f} s, surface {surface_s:.1f} s, colours {color_s:.1f} s, total "
            f"{grid_s + calibrate_s + surface_s + color_s:.1f} s; {len(vertices):,} vertices, "
            f"{len(faces):,} faces; σ on the grid from {grid.sigma.min():.3g} to "
            f"{grid.sigma.max():.3g}")
    return grid, result, dropped, line, threshold


def score(rasteriser: MeshRasteriser, surface: mesh.Mesh, poses, K, masks, clouds,
          radius: float, preview: Path | None = None) -> list[str]:
    """[IoU mean, IoU worst view, Chamfer vs each reference cloud] of one mesh on the views."""
    H, W = masks.shape[1:]
    rasteriser.set_mesh(surface)
    ious, visible = [], []
    for i, (pose, mask) in enumerate(zip(poses, masks)):
        image = rasteriser.render(pose, K, H, W)
        covered = image[..., 3] > 0
        ious.append((covered & mask).sum() / max(1, (covered | mask).sum()))
        origins, directions = get_rays(H, W, K, pose)  # z = 1 in the camera: t is camera z
        visible.append(origins[covered] + image[..., 3][covered][:, None] * directions[covered])
        if preview is not None and i == 0:
            write_png(preview, image[..., :3])
    row = [f"{np.mean(ious):.4f}", f"{np.min(ious):.4f}"]
    for cloud in clouds:
        distance = chamfer(np.concatenate(visible), cloud)
        row.append(f"{distance:.5f} ({100 * distance / radius:.2f} %)")
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path, help="a scene model.onnx")
    parser.add_argument("--data", default=None,
                        help="nerf_synthetic folder with transforms_test.json and test/*.png "
                             "(RGBA), or 'procedural'; none: timing only")
    parser.add_argument("--resolution", type=int, default=mesh.DEFAULT_RESOLUTION)
    parser.add_argument("--thresholds", type=parse_thresholds, default=["auto"],
                        help="comma-separated σ levels; 'auto' = the CLI's default (calibrated "
                             "on the model's own silhouettes), 'ln2' = ln 2/δ")
    parser.add_argument("--min-component", type=int, default=None)
    parser.add_argument("--views", type=int, default=None,
                        help="held-out views used (default: all 50 of a folder, 8 procedural)")
    parser.add_argument("--size", type=int, default=100, help="procedural views' size")
    parser.add_argument("--out", type=Path, default=None, help="also write the first mesh")
    parser.add_argument("--preview", type=Path, default=None,
                        help="write the first mesh rasterised from the first held-out view")
    args = show_defaults(parser).parse_args(argv)

    model = open_model(args.model)
    metadata = model.metadata
    occupancy = OccupancyGrid.from_metadata(metadata, str(args.model))
    box = mesh.scene_box(metadata, occupancy, str(args.model))
    min_component = (mesh.default_min_component(args.resolution) if args.min_component is None
                     else args.min_component)
    thresholds = list(args.thresholds)
    print(f"- machine: {machine()}")
    print(f"- model: {args.model} (kind {metadata['kind']}, occupancy grid "
          f"{'none' if occupancy is None else f'{occupancy.fraction:.1%} occupied'})")
    try:
        grid, first, dropped, line, thresholds[0] = timed_mesh(
            model, box, args.resolution, occupancy, thresholds[0], min_component)
    except UserError as error:
        print(f"bench_mesh: error: {error}", file=sys.stderr)
        return 2
    print(line)
    if args.out:
        mesh_files.write_mesh(args.out, first)
    if args.data is None:
        return 0

    if args.data == "procedural":
        poses, K, masks, truth = procedural_views(args.views or 8, args.size)
    else:
        poses, K, masks, truth = blender_views(Path(args.data), args.views)
    H, W = masks.shape[1:]
    clouds = [model_depth_points(model, poses, K, H, W)] + ([] if truth is None else [truth])
    print(f"- held-out views: {len(poses)} at {W}×{H} from {args.data}; model depth cloud "
          f"{len(clouds[0]):,} points" + ("" if truth is None else
                                          f", traced depth {len(truth):,} points"))
    surfaces = [(f"{thresholds[0]:.4g}" + (" (auto)" if args.thresholds[0] == "auto" else ""),
                 first, dropped)]
    for threshold in thresholds[1:]:
        if threshold == "auto":
            threshold = calibrate_on_training_views(model, grid).threshold
        elif threshold == "ln2":
            threshold = default_threshold(metadata)
        try:
            vertices, faces, normals, dropped = mesh.extract_surface(grid, threshold,
                                                                     min_component)
        except UserError as error:  # a level outside the σ range: say so in the table
            print(f"- threshold σ = {threshold:.4g}: {error}")
            continue
        surfaces.append((f"{threshold:.4g}", mesh.Mesh(vertices, faces, normals,
                                                        np.ones_like(vertices)), dropped))
    if truth is not None:
        vertices, faces, normals, _ = truth_surface(box, args.resolution)
        surfaces.append(("traced solid", mesh.Mesh(vertices, faces, normals,
                                                   np.ones_like(vertices)), 0))
    rasteriser = MeshRasteriser(0.5 * float(metadata["near"]), 2.0 * float(metadata["far"]))
    try:
        rows = [[label, f"{len(surface.vertices):,}", dropped]
                + score(rasteriser, surface, poses, K, masks, clouds,
                        float(metadata["scene_radius"]), args.preview if i == 0 else None)
                for i, (label, surface, dropped) in enumerate(surfaces)]
    finally:
        rasteriser.close()
    header = ["threshold σ", "vertices", "floaters dropped", "IoU mean", "IoU worst view",
              "Chamfer vs model depth"] + ([] if truth is None else ["Chamfer vs traced depth"])
    print(table(header, rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

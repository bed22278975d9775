"""Geometry out of a scene model: a coloured mesh by marching cubes on σ and a coloured point
cloud from rendered depth — torch-free (numpy, scikit-image). The PLY / OBJ files they go to:
`export.mesh_files`; a warped scene model's surface back in the world: `export.warped`.

Mesh: σ is evaluated on a grid of points over a box (`evaluate_sigma`, through any
`infer(points, directions) -> (rgb, sigma)`, e.g. an onnxruntime model's `run`), skipping the
points the model's occupancy grid marks empty (σ = 0 there, as every renderer of the project
skips them); blobs of fewer than `min_component` grid points above the threshold are dropped
(floaters); skimage's marching cubes extracts the iso-surface σ = threshold; each vertex takes
the colour the colour head gives looking along the inward normal (directions = −normal), i.e.
what a camera facing that bit of surface sees.

Frame: vertices, normals and points are written in the frame of the data file the model was
trained on (that file's own scale and origin), through the metadata's `data_from_world`
(`in_data_frame`; a Blender folder is loaded scaled by 1/3, and its mesh comes out at the file's
scale again), so the mesh lines up with the user's cameras. `--box` is given in that frame too.

Threshold: the σ of the surface, `export.threshold` (calibrated on the model by default).

Warped scene models (`export.format.scene_model`: forward, unbounded, i.e. captures): σ's grid
lies in the network's space, over the model's space up to its last sample (forward) or the
image of the world cube ± UNBOUNDED_GEOMETRY_EXTENT (unbounded, `scene_box`), or the image of a
`--box` (`warped_box`); the surface goes back to the world in `export.warped`. Points: a ray's
rendered depth is along its warped ray for a forward scene (`SceneModel.points_at`); an
unbounded scene keeps those inside ± UNBOUNDED_GEOMETRY_EXTENT unless `--box` says otherwise
(`default_points_box`).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
try:  # scikit-image: in the [mesh] and [train] extras, not in the viewer's plain install;
    from skimage import filters, measure  # --points needs none of it, --mesh asks for it first
except ModuleNotFoundError as error:  # (require_scikit_image, called by nerf-export's main)
    if error.name != "skimage":
        raise
    filters = measure = None

from export.format.conventions import from_data_frame, to_data_frame
from export.format.errors import UserError
from export.format.metadata import IMAGE_KIND
from export.format.occupancy import OccupancyGrid
from export.format.scene_model import FORWARD, UNBOUNDED_GEOMETRY_EXTENT, SceneModel, contract
from viewer.rays import get_rays

Infer = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""infer(points [n, 3], directions [n, 3]) -> (rgb [n, 3] in [0, 1], sigma [n] raw density)."""

DEFAULT_RESOLUTION = 256
DEFAULT_MIN_COMPONENT_AT_256 = 1000
"""Default floater size: a blob of fewer than 1000 grid points above the threshold at resolution
256 (a ball ~12 cells across, 6e-5 of the box's volume) is dropped; at another resolution the
default is the same volume, 1000 · (resolution/256)³ points."""
POINT_MIN_OPACITY = 0.5
"""Rays whose rendered opacity is at most this give no point (`depth_points`)."""


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: lower [3] and upper [3] corners, world units (float64)."""

    lower: np.ndarray
    upper: np.ndarray

    def __str__(self) -> str:
        return ",".join(f"{v:.4g}" for v in (*self.lower, *self.upper))


@dataclass
class SigmaGrid:
    """σ on grid points: sigma [nx, ny, nz] float32 (ReLU applied; 0 where skipped) at
    origin + spacing · (i, j, k); evaluated: how many points went through the model."""

    sigma: np.ndarray
    origin: np.ndarray
    spacing: float
    evaluated: int

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.sigma.shape)


@dataclass
class Mesh:
    """A triangle mesh: vertices [V, 3] float32 (world), faces [F, 3] int32 (counter-clockwise
    seen from outside), normals [V, 3] float32 (unit, outward), colors [V, 3] float32 in [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray


def in_data_frame(mesh: Mesh, data_from_world) -> Mesh:
    """`mesh` (model world frame) in the data file's frame: vertices through the similarity,
    normals turned by its rotation (unit length kept)."""
    T = np.asarray(data_from_world, np.float64)
    rotation = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    return Mesh(to_data_frame(mesh.vertices, T).astype(np.float32), mesh.faces,
                (np.asarray(mesh.normals, np.float64) @ rotation.T).astype(np.float32),
                mesh.colors)


def box_from_data_frame(box: Box, data_from_world) -> Box:
    """A box given in the data file's frame -> the model's frame (exact for the scale and offset
    loaders apply; under a rotation, the box around the turned corners)."""
    corners = np.array([[x, y, z] for x in (box.lower[0], box.upper[0])
                        for y in (box.lower[1], box.upper[1])
                        for z in (box.lower[2], box.upper[2])])
    moved = from_data_frame(corners, data_from_world)
    return Box(moved.min(axis=0), moved.max(axis=0))


# --- box and threshold -----------------------------------------------------------------------

def parse_box(text: str) -> Box | None:
    """argparse type for --box: "auto" (None) or "x0,y0,z0,x1,y1,z1" with x0 < x1 etc."""
    if text.strip().lower() == "auto":
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"must be auto or six numbers x0,y0,z0,x1,y1,z1, "
                                         f"got {text!r}")
    lower, upper = np.array(values[:3]), np.array(values[3:])
    if not (lower < upper).all():
        raise argparse.ArgumentTypeError(f"needs x0 < x1, y0 < y1, z0 < z1, got {text!r}")
    return Box(lower, upper)


def require_scikit_image() -> None:
    """Before a --mesh: without scikit-image (the viewer's plain install) one line says what
    to install, instead of a traceback after the σ grid."""
    if measure is None:
        raise UserError("--mesh needs scikit-image (marching cubes), not installed here: "
                        'pip install "nerf-onnx[mesh]" (in a clone: pip install ".[mesh]")')


def require_scene(metadata: dict, source: str) -> None:
    """UserError unless `metadata` is a scene model's (an image model has no box, no σ)."""
    if metadata.get("kind") == IMAGE_KIND:
        raise UserError(f"{source}: an image model has no scene box or density; --mesh and "
                        "--points need a scene model (kind nerf or fast)")


def scene_box(metadata: dict, occupancy: OccupancyGrid | None = None,
              source: str = "model") -> Box:
    """The `--box auto` box, in the network's space (warped for a warped scene model): the
    occupancy grid's box when the model has one, else the cube scene_center ± scene_radius
    from the metadata; a forward scene's ends at its last sample (beyond it z' reaches 1, the
    world's infinity), an unbounded scene's is the image of the world cube
    ± UNBOUNDED_GEOMETRY_EXTENT (`export.format.scene_model`)."""
    require_scene(metadata, source)
    scene_model = SceneModel.from_dict(metadata.get("scene_model"), source)
    if scene_model.contracted:
        half = float(contract([UNBOUNDED_GEOMETRY_EXTENT, 0.0, 0.0])[0])
        return Box(np.full(3, -half), np.full(3, half))
    if occupancy is not None:
        center = occupancy.center.astype(np.float64)
        radius = np.broadcast_to(occupancy.radius.astype(np.float64), (3,))
        lower, upper = center - radius, center + radius
    elif scene_model.kind == FORWARD:  # scene_center/radius are the world's
        lower, upper = _warped_views_box(metadata, scene_model)
    else:
        center = np.asarray(metadata["scene_center"], np.float64)
        radius = np.full(3, float(metadata["scene_radius"]))
        lower, upper = center - radius, center + radius
    if scene_model.kind == FORWARD:  # z' = −1 + 2t along the warped rays (d'z = 2)
        last = scene_model.sample_depths(int(metadata["n_samples"]), float(metadata["near"]),
                                         float(metadata["far"]))[-1]
        upper[2] = min(upper[2], -1.0 + 2.0 * float(last))
    return Box(lower, upper)


def _warped_views_box(metadata: dict, scene_model: SceneModel) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) [3] of a forward scene's training rays in NDC, from t = near to far: the
    box its samples fill (as `train.scene_model.warped_box`, without its margin)."""
    H, W = int(metadata["height"]), int(metadata["width"])
    K = np.asarray(metadata["intrinsics"], np.float64)
    ends = []
    for pose in np.asarray(metadata["poses"], np.float64):
        origins, directions = get_rays(H, W, K, pose)
        o, d, _ = scene_model.warp_rays(origins.reshape(-1, 3), directions.reshape(-1, 3))
        ends += [o + float(metadata["near"]) * d, o + float(metadata["far"]) * d]
    ends = np.concatenate(ends).astype(np.float64)
    return ends.min(axis=0), ends.max(axis=0)


def warped_box(box: Box, scene_model: SceneModel, points_per_side: int = 33) -> Box:
    """The box of the network's space that holds a model-frame `box` once warped: the bounds
    of its warped surface, sampled points_per_side² a face (exact for forward's NDC, whose
    extremes are corners; within a sample spacing for the contraction). A forward scene's
    box is cut at the near plane first (nothing nearer is in the model)."""
    lower, upper = box.lower.astype(np.float64), box.upper.astype(np.float64)
    if scene_model.kind == FORWARD:
        lower = lower.copy()
        lower[2] = max(lower[2], scene_model.near_plane)
        if not upper[2] > lower[2]:
            raise UserError(f"--box {box}: wholly nearer than the forward scene's near plane "
                            f"(z = {scene_model.near_plane:g} in the model's frame)")
    u = np.linspace(0.0, 1.0, points_per_side)
    a, b = np.meshgrid(u, u, indexing="ij")
    faces = []
    for axis in range(3):
        others = [k for k in range(3) if k != axis]
        for side in (lower[axis], upper[axis]):
            face = np.empty(a.shape + (3,))
            face[..., axis] = side
            face[..., others[0]] = lower[others[0]] + a * (upper[others[0]] - lower[others[0]])
            face[..., others[1]] = lower[others[1]] + b * (upper[others[1]] - lower[others[1]])
            faces.append(face.reshape(-1, 3))
    warped = scene_model.warp_points(np.concatenate(faces))
    return Box(warped.min(axis=0), warped.max(axis=0))


def default_min_component(resolution: int) -> int:
    """DEFAULT_MIN_COMPONENT_AT_256 scaled to `resolution` (the same volume), at least 1."""
    return max(1, round(DEFAULT_MIN_COMPONENT_AT_256 * (resolution / 256.0) ** 3))


# --- σ on a grid -----------------------------------------------------------------------------

def grid_axes(box: Box, resolution: int) -> tuple[list[np.ndarray], float]:
    """The grid's point coordinates along x, y, z ([n_axis] float32 each) and its spacing:
    `resolution` points along the longest side, the same spacing along the others (at least 2
    points each), starting at box.lower and covering the box."""
    if int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution!r}")
    extent = box.upper - box.lower
    spacing = float(extent.max()) / (resolution - 1)
    counts = [max(2, int(math.ceil(e / spacing - 1e-6)) + 1) for e in extent]
    axes = [(box.lower[a] + spacing * np.arange(n)).astype(np.float32)
            for a, n in enumerate(counts)]
    return axes, spacing


def _slab_points(axes: list[np.ndarray], start: int, stop: int) -> np.ndarray:
    """[stop − start, ny, nz, 3] float32 grid points of x planes start..stop−1."""
    x, y, z = np.meshgrid(axes[0][start:stop], axes[1], axes[2], indexing="ij")
    return np.stack((x, y, z), axis=-1)


def evaluate_sigma(infer: Infer, box: Box, resolution: int = DEFAULT_RESOLUTION,
                   occupancy: OccupancyGrid | None = None, chunk: int = 1 << 16,
                   progress: Callable[[int, int], None] | None = None) -> SigmaGrid:
    """σ at every grid point of `box` (`grid_axes`), ReLU applied.

    Points in cells the occupancy grid marks empty are not evaluated (σ = 0). infer: see
    `Infer`; σ does not depend on the direction, so every point looks along +z.
    progress(done, total): called after each chunk with points evaluated so far and in all.
    """
    axes, spacing = grid_axes(box, resolution)
    shape = tuple(len(a) for a in axes)
    planes = max(1, (4 * chunk) // (shape[1] * shape[2]))  # x planes per slab: ~4 chunks
    if occupancy is None:
        keep = None
        total = int(np.prod(shape))
    else:  # a first pass finds the points to evaluate, so the progress bar knows its total
        keep = np.empty(shape, bool)
        for start in range(0, shape[0], planes):
            stop = min(start + planes, shape[0])
            keep[start:stop] = occupancy.occupied(_slab_points(axes, start, stop))
        total = int(keep.sum())
    sigma = np.zeros(shape, np.float32)
    done = 0
    for start in range(0, shape[0], planes):
        stop = min(start + planes, shape[0])
        points = _slab_points(axes, start, stop).reshape(-1, 3)
        mask = None if keep is None else keep[start:stop].reshape(-1)
        if mask is not None:
            points = points[mask]
        values = np.zeros(len(points), np.float32)
        for first in range(0, len(points), chunk):
            part = points[first:first + chunk]
            directions = np.broadcast_to(np.float32([0.0, 0.0, 1.0]), part.shape)
            values[first:first + chunk] = np.asarray(infer(part, directions)[1]).reshape(-1)
            done += len(part)
            if progress is not None:
                progress(done, total)
        np.maximum(values, 0.0, out=values)
        slab = sigma[start:stop].reshape(-1)  # a view: writes land in sigma
        if mask is None:
            slab[:] = values
        else:
            slab[mask] = values
    return SigmaGrid(sigma, np.array([a[0] for a in axes], np.float64), spacing, done)


# --- surface ---------------------------------------------------------------------------------

def drop_small_components(inside: np.ndarray, min_size: int) -> tuple[np.ndarray, int]:
    """inside: bool [nx, ny, nz]. Returns (inside without the 26-connected blobs of fewer than
    `min_size` points, how many blobs were dropped)."""
    if min_size <= 1:
        return inside, 0
    labels, count = measure.label(inside, connectivity=3, return_num=True)
    sizes = np.bincount(labels.reshape(-1), minlength=count + 1)
    small = sizes < min_size
    small[0] = False  # label 0 is the outside
    if not small.any():
        return inside, 0
    return inside & ~small[labels], int(small.sum())


def _sigma_range(grid: SigmaGrid) -> str:
    return (f"σ on the {'×'.join(map(str, grid.shape))} grid from {grid.sigma.min():.4g} to "
            f"{grid.sigma.max():.4g}, {grid.evaluated:,} points evaluated")


def extract_surface(grid: SigmaGrid, threshold: float, min_component: int = 1
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Marching cubes on σ = threshold after dropping blobs of fewer than `min_component`
    points above it. Returns vertices [V, 3] float32 (world), faces [F, 3] int32
    (counter-clockwise from outside), normals [V, 3] float32 (unit, outward,
    `surface_normals`) and how many blobs were dropped. UserError when no surface crosses the
    grid."""
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    inside = grid.sigma > threshold
    if not inside.any():
        raise UserError(f"no surface: threshold σ = {threshold:.4g} is above every σ found "
                        f"({_sigma_range(grid)}); choose a lower --threshold")
    if inside.all():
        raise UserError(f"no surface: threshold σ = {threshold:.4g} is below every σ found "
                        f"({_sigma_range(grid)}); choose a higher --threshold or a larger --box")
    kept, dropped = drop_small_components(inside, min_component)
    if not kept.any():
        raise UserError(f"no surface: every blob above σ = {threshold:.4g} is smaller than "
                        f"--min-component {min_component} points ({_sigma_range(grid)})")
    # a dropped blob's points go to 0: all its neighbours are below the threshold, so no
    # other surface moves
    volume = grid.sigma if dropped == 0 else np.where(kept | ~inside, grid.sigma, 0.0)
    vertices, faces, _, _ = measure.marching_cubes(
        volume.astype(np.float32, copy=False), level=float(threshold),
        gradient_direction="descent", allow_degenerate=False)
    normals = surface_normals(kept, vertices)
    vertices = (vertices * grid.spacing + grid.origin).astype(np.float32)
    faces = faces[:, ::-1].astype(np.int32)  # skimage winds them clockwise seen from outside
    return vertices, np.ascontiguousarray(faces), normals, dropped


NORMAL_BLUR_CELLS = 1.0
"""Gaussian blur (in grid cells) of the inside indicator whose gradient gives the normals."""


def surface_normals(inside: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """[V, 3] float32 unit outward normals at vertices [V, 3] (grid index coordinates): minus
    the gradient of the inside indicator blurred by NORMAL_BLUR_CELLS, by central differences
    of trilinear lookups.

    Why not σ's own gradient (what marching cubes returns): a trained NeRF's σ jumps by orders
    of magnitude within a cell, so its two-point differences swing by tens of degrees from one
    vertex to the next (a step-σ sphere at 32³: up to 48° off the radial; this: under 8°)."""
    blurred = filters.gaussian(inside.astype(np.float32), sigma=NORMAL_BLUR_CELLS,
                               mode="nearest", preserve_range=True)
    gradient = np.empty(vertices.shape, np.float64)
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = 0.5
        gradient[:, axis] = (_trilinear(blurred, vertices + step)
                             - _trilinear(blurred, vertices - step))
    length = np.linalg.norm(gradient, axis=1, keepdims=True)
    flat = length[:, 0] < 1e-12  # a vertex with no gradient at all: any unit vector will do
    normals = -gradient / np.where(flat[:, None], 1.0, length)
    normals[flat] = (0.0, 0.0, 1.0)
    return normals.astype(np.float32)


def _trilinear(volume: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """volume [nx, ny, nz] at fractional index coordinates [n, 3] (clamped to the grid) -> [n]."""
    shape = np.array(volume.shape)
    coords = np.clip(coords, 0.0, shape - 1.0)
    low = np.minimum(np.floor(coords).astype(np.int64), shape - 2)
    frac = coords - low
    result = np.zeros(len(coords))
    for corner in range(8):
        offset = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        weight = np.prod(np.where(offset, frac, 1.0 - frac), axis=1)
        i, j, k = (low + offset).T
        result += weight * volume[i, j, k]
    return result


def vertex_colors(infer: Infer, vertices: np.ndarray, normals: np.ndarray,
                  chunk: int = 1 << 16) -> np.ndarray:
    """[V, 3] float32: the colour head at each vertex looking along its inward normal
    (directions = −normals). vertices, normals: [V, 3]."""
    colors = np.empty((len(vertices), 3), np.float32)
    for first in range(0, len(vertices), chunk):
        rgb, _ = infer(vertices[first:first + chunk], -normals[first:first + chunk])
        colors[first:first + chunk] = rgb
    return np.clip(colors, 0.0, 1.0)


def extract_mesh(infer: Infer, grid: SigmaGrid, threshold: float, min_component: int = 1,
                 chunk: int = 1 << 16) -> tuple[Mesh, int]:
    """`extract_surface` + `vertex_colors`: (the coloured mesh, blobs dropped). A warped scene
    model's grid: `export.warped.extract_mesh`."""
    vertices, faces, normals, dropped = extract_surface(grid, threshold, min_component)
    return Mesh(vertices, faces, normals, vertex_colors(infer, vertices, normals, chunk)), dropped


# --- point cloud -----------------------------------------------------------------------------

def depth_points(origins, directions, depth, opacity, rgb, min_opacity: float = POINT_MIN_OPACITY,
                 scene_model: SceneModel = SceneModel()) -> tuple[np.ndarray, np.ndarray]:
    """Points where rendered rays stop, with their colour.

    origins, directions: [n, 3] world rays (directions not normalised: depth is along them);
    depth: [n] Σ wᵢtᵢ, opacity: [n] Σ wᵢ, rgb: [n, 3] Σ wᵢcᵢ (the compositor's outputs).
    Rays with opacity > min_opacity give the world point at depth/opacity, the expected depth
    of what the ray hit (o + t·d; a forward scene's t is along its warped ray,
    `SceneModel.points_at`), coloured rgb/opacity. Returns points [m, 3] and colors [m, 3]
    float32.
    """
    opacity = np.asarray(opacity, np.float32).reshape(-1)
    hit = opacity > min_opacity
    alpha = opacity[hit][:, None]
    t = np.asarray(depth, np.float32).reshape(-1)[hit] / alpha[:, 0]
    points = scene_model.points_at(np.asarray(origins, np.float32).reshape(-1, 3)[hit],
                                   np.asarray(directions, np.float32).reshape(-1, 3)[hit], t)
    colors = np.clip(np.asarray(rgb, np.float32).reshape(-1, 3)[hit] / alpha, 0.0, 1.0)
    return points.astype(np.float32), colors.astype(np.float32)


def inside_box(points, box: Box) -> np.ndarray:
    """[n] bool: points [n, 3] within `box` (its faces included)."""
    points = np.asarray(points, np.float64)
    return ((points >= box.lower) & (points <= box.upper)).all(axis=-1)


def default_points_box(metadata: dict) -> Box | None:
    """The model-frame box `--points` keeps without --box: an unbounded scene's world cube
    ± UNBOUNDED_GEOMETRY_EXTENT about its centre; None (every point) otherwise."""
    if not SceneModel.from_dict(metadata.get("scene_model")).contracted:
        return None
    return Box(np.full(3, -UNBOUNDED_GEOMETRY_EXTENT), np.full(3, UNBOUNDED_GEOMETRY_EXTENT))

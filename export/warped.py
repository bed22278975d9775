"""Geometry of a warped scene model (a capture: forward or unbounded,
`export.format.scene_model`), after `export.mesh` has evaluated its σ grid in the network's
space (NDC, the contracted cube), where the field's own resolution is: a world grid would spend
its points on a forward scene's far room, or miss it.

- The surface comes back in the world (`extract_mesh`): vertices unwarped, normals turned by
  the warp's Jacobian (`unwarp_normals`), each vertex coloured by the network at its warped
  point looking along the world's inward normal.
- What no training view sees goes (`seen_by_views`, `drop_unseen_faces`): a capture's field is
  unconstrained behind its surfaces and beyond its room, and marching cubes meshes whatever fog
  is there. The views look through the σ grid itself (`DepthView`, made by
  `export.cli.depth_views`), at the surface the mesh will have.

An unbounded scene's σ grid holds σ per unit of its sample spacing s
(`SceneModel.sample_density`), so that one iso-level is the same opacity a sample step near the
cameras and out in the room.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from export.format.progress import progress_bar
from export.format.scene_model import FORWARD, SceneModel, to_sample_space
from export.mesh import Infer, Mesh, SigmaGrid, extract_surface, vertex_colors
from export.threshold import grid_first_crossings
from viewer.rays import get_rays


def extract_mesh(infer: Infer, grid: SigmaGrid, threshold: float, scene_model: SceneModel,
                 min_component: int = 1, chunk: int = 1 << 16) -> tuple[Mesh, int]:
    """`export.mesh.extract_mesh` of a warped scene model's grid (in the network's space):
    (the coloured mesh in the world, blobs dropped)."""
    vertices, faces, normals, dropped = extract_surface(grid, threshold, min_component)
    world = scene_model.unwarp_points(within_warped_space(scene_model, vertices))
    world_normals = unwarp_normals(scene_model, world, normals)
    colors = vertex_colors(infer, vertices, world_normals, chunk)
    return Mesh(world.astype(np.float32), faces, world_normals, colors), dropped


WARPED_SPACE_EDGE = 1e-6
"""How far inside the end of the warped space (an unbounded scene's ‖y‖∞ = 2, a forward
scene's z' = 1: the world's infinity) `within_warped_space` keeps a vertex."""


def in_warped_space(scene_model: SceneModel, points) -> np.ndarray:
    """[...] bool: warped points [..., 3] that are the image of a world point (an unbounded
    scene's ‖y‖∞ < 2, a forward scene's z' < 1; every point of an object's)."""
    points = np.asarray(points, np.float64)
    if scene_model.contracted:
        return np.max(np.abs(points), axis=-1) < 2.0
    if scene_model.kind == FORWARD:
        return points[..., 2] < 1.0
    return np.ones(points.shape[:-1], bool)


def within_warped_space(scene_model: SceneModel, points) -> np.ndarray:
    """Warped points [V, 3] moved just inside the end of the warped space where they lie at or
    beyond it (a vertex marching cubes put between the last point with σ and the first
    beyond the end, whose σ is 0), so that every one has a world point (float64)."""
    points = np.array(points, np.float64)
    edge = 2.0 * (1.0 - WARPED_SPACE_EDGE)
    if scene_model.contracted:
        r = np.max(np.abs(points), axis=-1, keepdims=True)
        points *= np.minimum(1.0, edge / np.maximum(r, 1e-300))
    elif scene_model.kind == FORWARD:
        points[:, 2] = np.minimum(points[:, 2], 1.0 - WARPED_SPACE_EDGE)
    return points


def unwarp_normals(scene_model: SceneModel, world_points, normals) -> np.ndarray:
    """[V, 3] float32 unit normals in the world of a surface whose normals in the warped
    space are `normals` [V, 3], at its world points [V, 3]: a normal is a covector, so it
    turns by Jᵀ, J = ∂warp/∂world at the point (central differences, float64)."""
    p = np.asarray(world_points, np.float64)
    n = np.asarray(normals, np.float64)
    h = 1e-6 * (1.0 + np.max(np.abs(p), axis=1, keepdims=True))
    turned = np.zeros_like(p)
    for axis in range(3):
        step = np.zeros_like(p)
        step[:, axis] = h[:, 0]
        column = (scene_model.warp_points(p + step) - scene_model.warp_points(p - step)) / (2 * h)
        turned[:, axis] = np.einsum("vi,vi->v", column, n)  # (Jᵀ n)_axis = Σᵢ J_i,axis nᵢ
    length = np.linalg.norm(turned, axis=1, keepdims=True)
    return (turned / np.maximum(length, 1e-300)).astype(np.float32)


# --- what the training views see ------------------------------------------------------------

CARVE_CELLS = 3.0
"""`seen_by_views`: a view sees a point up to this many grid spacings behind the surface its
pixel's ray meets first."""
CARVE_WIDTH = 128
"""The training views `seen_by_views` looks through are this many rays wide at most."""


@dataclass
class DepthView:
    """A training view's rays, as the geometry looks through them: pose [4, 4]
    camera-to-world (model frame, OpenCV axes), K [3, 3] at h × w = depth's shape; depth
    [h, w] where each pixel's ray turns half opaque in the σ grid (t as the samples count it;
    `threshold.grid_surface_depths`), +inf where it never does."""

    pose: np.ndarray
    K: np.ndarray
    depth: np.ndarray


def seen_by_views(points, scene_model: SceneModel, views: list[DepthView], grid: SigmaGrid,
                  level: float, near: float, far: float, chunk: int = 1 << 20) -> np.ndarray:
    """[n] bool: warped points [n, 3] (the network's space) of the surface {σ > level} that
    some training view sees.

    A capture's field is unconstrained behind its surfaces and beyond its room, and marching
    cubes meshes whatever fog is there, and a surface's back, which no photo shows either. A
    point is seen when, in some view, the ray of the pixel it projects to meets the surface
    first no more than CARVE_CELLS grid spacings before it (in the sample space: NDC depth t,
    an unbounded scene's s; `threshold.grid_first_crossings`). The surface's own, not the
    field's opacity: fog below the level, which the mesh does not have, hides nothing (a
    wall behind fern's fog stays). Warped scene models only: an object's σ grid already lies
    within its visual hull."""
    if not scene_model.warped:
        raise ValueError("seen_by_views is for warped scene models (forward, unbounded)")
    forward = scene_model.kind == FORWARD
    tolerance = CARVE_CELLS * grid.spacing * (0.5 if forward else 1.0)  # z' = −1 + 2t
    surfaces = []
    for view in progress_bar(views, desc="surface seen", unit="view", disable=None):
        h, w = view.depth.shape
        origins, directions = get_rays(h, w, view.K, view.pose)
        first = grid_first_crossings(grid, origins, directions, near, far, level,
                                     scene_model).reshape(h, w)
        surfaces.append(to_sample_space(first) if scene_model.contracted else first)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    seen = np.zeros(len(points), bool)
    for first in range(0, len(points), chunk):
        warped = points[first:first + chunk]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            world = scene_model.unwarp_points(within_warped_space(scene_model, warped))
        part = seen[first:first + chunk]  # a view: writes land in seen
        for view, surface in zip(views, surfaces):
            pose, K = np.asarray(view.pose, np.float64), np.asarray(view.K, np.float64)
            camera = (world - pose[:3, 3]) @ pose[:3, :3]  # Rᵀ(p − c), row by row
            z = camera[:, 2]
            front = z > 1e-9
            z_safe = np.where(front, z, 1.0)
            u = np.rint(K[0, 0] * camera[:, 0] / z_safe + K[0, 2])
            v = np.rint(K[1, 1] * camera[:, 1] / z_safe + K[1, 2])
            h, w = surface.shape
            inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            t = 0.5 * (warped[:, 2] + 1.0) if forward else z  # along the pixel's ray
            q = to_sample_space(t) if scene_model.contracted else t
            rows, cols = v[inside].astype(np.int64), u[inside].astype(np.int64)
            part[inside] |= q[inside] <= surface[rows, cols] + tolerance
    return seen


def drop_unseen_faces(result: Mesh, seen: np.ndarray) -> tuple[Mesh, int]:
    """(`result` without the faces none of whose vertices is `seen` [V] bool, and without the
    vertices no face keeps; how many faces went)."""
    keep = seen[result.faces].any(axis=1)
    faces = result.faces[keep]
    used = np.zeros(len(result.vertices), bool)
    used[faces.reshape(-1)] = True
    renumber = np.cumsum(used) - 1
    return Mesh(result.vertices[used], renumber[faces].astype(np.int32), result.normals[used],
                result.colors[used]), int((~keep).sum())

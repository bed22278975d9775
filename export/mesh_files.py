"""The files geometry goes to (`export.mesh`'s meshes and point clouds): binary little-endian
PLY (x y z, nx ny nz, uchar red green blue; faces as uchar-counted int lists) and OBJ with
`v x y z r g b` colours, which MeshLab, Blender and trimesh read. Each is written to a
temporary file and renamed (`atomic_path`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from export.format.errors import UserError, atomic_path
from export.mesh import Mesh

MESH_SUFFIXES = (".ply", ".obj")
_ROWS_PER_WRITE = 1 << 17  # rows formatted per OBJ write: one C-level % per block, bounded memory


def _to_uint8(colors: np.ndarray) -> np.ndarray:
    return np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)


def _ply_header(vertices: int, faces: int | None, normals: bool, comment: str) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", f"comment {comment}",
             f"element vertex {vertices}", "property float x", "property float y",
             "property float z"]
    if normals:
        lines += ["property float nx", "property float ny", "property float nz"]
    lines += ["property uchar red", "property uchar green", "property uchar blue"]
    if faces is not None:
        lines += [f"element face {faces}", "property list uchar int vertex_indices"]
    return ("\n".join(lines + ["end_header"]) + "\n").encode("ascii")


def _write_ply(path: Path, points: np.ndarray, colors: np.ndarray, normals=None, faces=None,
               comment: str = "nerf-onnx") -> None:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rows = np.empty(len(points), dtype=np.dtype(fields))  # packed: no padding between fields
    rows["x"], rows["y"], rows["z"] = np.asarray(points, np.float32).T
    if normals is not None:
        rows["nx"], rows["ny"], rows["nz"] = np.asarray(normals, np.float32).T
    rows["red"], rows["green"], rows["blue"] = _to_uint8(colors).T
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(_ply_header(len(points), None if faces is None else len(faces),
                            normals is not None, comment))
        f.write(rows.tobytes())
        if faces is not None:
            face_rows = np.empty(len(faces), dtype=np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
            face_rows["n"] = 3
            face_rows["v"] = faces
            f.write(face_rows.tobytes())


def write_ply(path, mesh: Mesh) -> Path:
    """Binary little-endian PLY: vertex x y z nx ny nz (float) red green blue (uchar), face
    vertex_indices (uchar count, int indices). Written atomically."""
    _write_ply(Path(path), mesh.vertices, mesh.colors, mesh.normals, mesh.faces,
               comment="nerf-onnx mesh, world frame of the training data")
    return Path(path)


def _write_rows(f, template: str, values: np.ndarray) -> None:
    """Format the rows of `values` [n, k] with `template` (one line, k fields) in blocks."""
    for first in range(0, len(values), _ROWS_PER_WRITE):
        block = values[first:first + _ROWS_PER_WRITE]
        f.write((template * len(block)) % tuple(block.reshape(-1).tolist()))


def write_obj(path, mesh: Mesh) -> Path:
    """Wavefront OBJ: `v x y z r g b` (colours as 0..1 floats, the extension MeshLab, Blender and
    trimesh read), `vn`, and `f a//a b//b c//c` (1-based). Written atomically."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "w", encoding="ascii") as f:
        f.write(f"# nerf-onnx mesh, world frame of the training data\n"
                f"# {len(mesh.vertices)} vertices, {len(mesh.faces)} faces\n")
        _write_rows(f, "v %.6f %.6f %.6f %.4f %.4f %.4f\n",
                    np.concatenate((mesh.vertices, mesh.colors), axis=1).astype(np.float64))
        _write_rows(f, "vn %.4f %.4f %.4f\n", mesh.normals.astype(np.float64))
        one_based = (mesh.faces.astype(np.int64) + 1).repeat(2, axis=1)
        _write_rows(f, "f %d//%d %d//%d %d//%d\n", one_based)
    return path


def write_mesh(path, mesh: Mesh) -> Path:
    """`write_ply` or `write_obj` by the suffix of `path` (MESH_SUFFIXES)."""
    suffix = Path(path).suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise UserError(f"{path}: a mesh is written as .ply or .obj, not {suffix or 'no suffix'}")
    return write_ply(path, mesh) if suffix == ".ply" else write_obj(path, mesh)


def write_points(path, points: np.ndarray, colors: np.ndarray) -> Path:
    """Binary little-endian PLY point cloud: vertex x y z (float) red green blue (uchar).
    points, colors: [n, 3]. Written atomically."""
    _write_ply(Path(path), points, colors,
               comment="nerf-onnx point cloud, world frame of the training data")
    return Path(path)

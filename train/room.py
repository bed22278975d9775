"""A textured room, rendered analytically: captures with known cameras for structure-from-motion.

Torch-free (numpy, Pillow). `train.procedural`'s scene is an object over black with checkers and
stripes, repeated texture that feature matching confuses; this one is the inside of a box room
(ROOM) whose walls, floor and ceiling carry random blob textures at two scales, with a textured
pillar (PILLAR) in the middle, so that every view is full of distinct SIFT features at many
depths. Two camera sets:

    forward   cameras on a small loop 3 m from the back wall, all looking at it (LLFF-like);
              no pillar (it would hide the wall)
    orbit     cameras on a ring around the pillar, looking at it: a 360° capture

`render_room` ray-casts one view (pixel centres at integers, OpenCV axes, as everywhere);
`room_capture` writes a capture's images and returns the true cameras the tests and
`bench/bench_sfm.py` compare structure-from-motion against.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from PIL import Image

ROOM = np.array([[-2.0, -2.0, 0.0], [2.0, 2.0, 3.0]])
"""The room's box (x, y, z min; max), metres; z is up."""
PILLAR = np.array([[-0.25, -0.25, 0.0], [0.25, 0.25, 1.6]])
"""The pillar in the middle (orbit captures look at it)."""
FORWARD_TARGET = np.array([0.0, -2.0, 1.1])
"""What forward captures look at: a point on the back wall."""
ORBIT_RADIUS = 1.3
COARSE, FINE = 48, 160
"""Texture grid sizes per face: blobs of ~8 cm and of ~2.5 cm on a 4 m wall."""
NERF_DETAIL = (12, 40)
"""... and for the NeRF captures (`room_transforms`): blobs of ~30 and ~10 cm, a few pixels
each at 200 px, where the SfM texture is pixel noise no field can interpolate."""


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """[4, 4] camera-to-world, OpenCV axes (x right, y down, z forward), z towards `target`."""
    position = np.asarray(position, np.float64)
    forward = np.asarray(target, np.float64) - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = position
    return pose


def forward_poses(views: int) -> np.ndarray:
    """[views, 4, 4] cameras on a loop about 3 m from the back wall, all facing it."""
    poses = []
    for i in range(views):
        angle = 2 * math.pi * i / views
        position = [0.6 * math.cos(angle), 0.9 + 0.3 * math.sin(angle),
                    1.2 + 0.25 * math.sin(2 * angle)]
        poses.append(look_at(position, FORWARD_TARGET + [0.4 * math.sin(angle), 0.0, 0.0]))
    return np.stack(poses)


def orbit_poses(views: int) -> np.ndarray:
    """[views, 4, 4] cameras on a ring of ORBIT_RADIUS around the pillar, looking at it."""
    poses = []
    for i in range(views):
        angle = 2 * math.pi * i / views
        position = [ORBIT_RADIUS * math.cos(angle), ORBIT_RADIUS * math.sin(angle),
                    1.3 + 0.15 * math.sin(3 * angle)]
        poses.append(look_at(position, [0.0, 0.0, 0.9]))
    return np.stack(poses)


def _texture(seed: int, size: int) -> np.ndarray:
    return np.random.default_rng(seed).random((size, size, 3)).astype(np.float32)


def _lookup(texture: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup at u, v in [0, 1] (clamped)."""
    n = texture.shape[0] - 1
    x, y = np.clip(u, 0, 1) * n, np.clip(v, 0, 1) * n
    x0, y0 = np.minimum(x.astype(int), n - 1), np.minimum(y.astype(int), n - 1)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    top = texture[y0, x0] * (1 - fx) + texture[y0, x0 + 1] * fx
    bottom = texture[y0 + 1, x0] * (1 - fx) + texture[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _box_faces(origin, directions, box, inside: bool, seed: int, best, colour,
               detail=(COARSE, FINE)) -> None:
    """Ray-cast the 6 faces of `box` (seen from inside or outside), nearest hit wins."""
    extent = box[1] - box[0]
    for axis in range(3):
        for side in range(2):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (box[side, axis] - origin[axis]) / directions[..., axis]
            hit = origin + t[..., None] * directions
            others = [a for a in range(3) if a != axis]
            within = np.all([(hit[..., a] >= box[0, a] - 1e-9) & (hit[..., a] <= box[1, a] + 1e-9)
                             for a in others], axis=0)
            facing = (directions[..., axis] > 0) == (side == 1) if inside else \
                (directions[..., axis] < 0) == (side == 1)
            closer = (t > 0) & within & facing & (t < best)
            u, v = ((hit[..., a] - box[0, a]) / extent[a] for a in others)
            face = seed + 10 * axis + side
            texture = 0.6 * _lookup(_texture(face, detail[0]), u, v) \
                + 0.4 * _lookup(_texture(100 + face, detail[1]), u, v)
            colour[closer] = texture[closer]
            best[closer] = t[closer]


def render_room(pose: np.ndarray, K: np.ndarray, width: int, height: int,
                pillar: bool = False, detail=(COARSE, FINE)) -> np.ndarray:
    """[H, W, 3] uint8 view of the room from camera-to-world `pose` (OpenCV) with intrinsics K;
    detail: the two texture grids' sizes per face (COARSE, FINE: what SIFT needs)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T
    directions = pixels @ np.asarray(pose)[:3, :3].T
    origin = np.asarray(pose)[:3, 3]
    best = np.full((height, width), np.inf)
    colour = np.zeros((height, width, 3), np.float32)
    _box_faces(origin, directions, ROOM, True, 0, best, colour, detail)
    if pillar:
        _box_faces(origin, directions, PILLAR, False, 50, best, colour, detail)
    return (np.clip(colour, 0, 1) * 255 + 0.5).astype(np.uint8)


def room_capture(folder: Path, views: int = 8, width: int = 240, height: int = 180,
                 kind: str = "forward", suffix: str = ".png", focal: float | None = None,
                 detail=(COARSE, FINE)) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Write `views` images of the room into `folder` (kind "forward" or "orbit"); returns
    (names, true camera-to-world poses [N, 4, 4] OpenCV, K with pixel centres at integers)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    focal = 0.8 * width if focal is None else focal
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    poses = {"forward": forward_poses, "orbit": orbit_poses}[kind](views)
    names = []
    for i, pose in enumerate(poses):
        name = f"view_{i:02d}{suffix}"
        Image.fromarray(render_room(pose, K, width, height, pillar=kind == "orbit",
                                    detail=detail)).save(folder / name)
        names.append(name)
    return names, poses, K


def room_transforms(folder: Path, views: int = 48, width: int = 200, height: int = 150,
                    kind: str = "orbit") -> Path:
    """A capture of the room as a nerfstudio transforms.json beside images/ (the form most real
    captures arrive in): the orbit around the pillar with the room behind it, a 360° capture
    with known cameras for training (tests/train/test_unbounded.py, bench/bench_unbounded.py),
    its train and test lists split as LLFF's (every 8th view from the first is a test view).
    Returns the transforms.json path."""
    folder = Path(folder)
    names, poses, K = room_capture(folder / "images", views, width, height, kind,
                                   detail=NERF_DETAIL)
    gl_from_cv = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL's
    document = {"camera_model": "PINHOLE", "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
                # transforms.json's principal point is in image-plane coordinates
                "cx": float(K[0, 2] + 0.5), "cy": float(K[1, 2] + 0.5), "w": width, "h": height,
                "frames": [{"file_path": f"images/{name}",
                            "transform_matrix": (pose @ gl_from_cv).tolist()}
                           for name, pose in zip(names, poses)],
                # the LLFF protocol: every 8th view from the first is a test view
                "train_filenames": [f"images/{n}" for i, n in enumerate(names) if i % 8],
                "test_filenames": [f"images/{n}" for i, n in enumerate(names) if not i % 8]}
    path = folder / "transforms.json"
    path.write_text(json.dumps(document, indent=2) + "\n")
    return path

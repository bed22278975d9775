"""transforms.json scenes: nerf_synthetic splits and nerfstudio / instant-ngp files -> frames.

Torch-free (json, numpy, Pillow). Three layouts, one parser:

    nerf_synthetic  a folder with transforms_{train,val,test}.json, one file per split;
                    `camera_angle_x`, extension-less `file_path`s to RGBA PNGs
    nerfstudio      transforms.json (ns-process-data, Polycam and Record3D exports)
    instant-ngp     transforms.json (colmap2nerf.py, record3d2nerf.py)

What the keys mean (nerfstudio's "Data conventions" page; instant-ngp's
docs/nerf_dataset_tips.md and src/nerf_loader.cu):

    transform_matrix  camera-to-world [4, 4] (or [3, 4]) with OpenGL camera axes (x right, y up,
                      z back); converted once here with `conventions.GL_TO_CV`
    fl_x, fl_y        focal lengths in pixels; else camera_angle_x / camera_angle_y (radians,
                      the full field of view) at the image's width / height; one axis given,
                      the other gets the same focal (square pixels, as instant-ngp does)
    cx, cy            principal point in image-plane coordinates (cx = W/2 is the centre, the
                      default); `conventions.from_file_intrinsics` moves it to pixel centres
    w, h              the image size the intrinsics are for: the image must have that size
    k1 … k4, p1, p2   distortion: refused unless 0 (the loader models pinholes;
                      `nerf-train undistort` makes a pinhole copy, `read_lenses`)
    camera_model      PINHOLE, SIMPLE_PINHOLE or OPENCV (with zero distortion); others refused
    file_path         relative to the json's folder (or absolute); with or without an
                      extension (without: .png, .jpg, .jpeg are tried in that order)
    {split}_filenames nerfstudio's lists of the train / val / test images of one file
    aabb, scale, offset, aabb_scale
                      instant-ngp's box: it maps a point p to scale·p + offset (defaults 0.33
                      and 0.5) and marches rays through the unit cube [0, 1]³ grown aabb_scale
                      times (default 1) about its centre; in the file's own frame that is the
                      cube centred at (0.5 − offset)/scale with half side aabb_scale/(2·scale).
                      `aabb` [[min], [max]] sets scale and offset as instant-ngp does
                      (scale = 1/longest side, the box's centre -> 0.5).

Every key may sit at the top level (all frames) or in a frame (that frame; it wins). Frames keep
the JSON's order (instant-ngp sorts them by file_path; lego_100.npz was built in JSON order).
Poses stay in the file's world frame and units: `train.data` applies the nerf_synthetic 1/3
scale. Bounds (near, far and the scene box) for a transforms.json: `derive_bounds`.

Every problem raises `UserError` with one line naming the json and the frame or key.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from export.format.conventions import GL_TO_CV, from_file_intrinsics
from export.format.errors import UserError, read_json
from export.format.posefile import check_poses
from train.images import IMAGE_SUFFIXES
from train.scene import look_at_point

SPLIT_FILE = "transforms_{}.json"
SINGLE_FILE = "transforms.json"
ALL = "all"
"""The split of every frame of a single transforms.json."""
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "OPENCV")
LENS_MODELS = PINHOLE_MODELS + ("OPENCV_FISHEYE",)
"""The camera models `nerf-train undistort` takes (nerfstudio's OPENCV: k1, k2, p1, p2 and a
k3; OPENCV_FISHEYE: k1 … k4)."""
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y")
NGP_SCALE, NGP_OFFSET, NGP_AABB_SCALE = 0.33, 0.5, 1.0
"""instant-ngp's defaults for `scale`, `offset` (each axis) and `aabb_scale`."""


@dataclass
class FrameSpec:
    """One frame of a transforms file, validated, its image not read yet."""

    source: Path
    """The json it came from (named by every error about it)."""
    index: int
    """Its position in that json's `frames`."""
    name: str
    """file_path without "./" and image extension, e.g. "test/r_0": the view's name."""
    image_path: Path
    pose: np.ndarray
    """[4, 4] float64 camera-to-world, OpenCV axes, in the file's units."""
    camera: dict = field(default_factory=dict)
    """The intrinsic keys that apply to it (INTRINSIC_KEYS; the frame's win over the top's)."""

    @property
    def where(self) -> str:
        return f"{self.source}: frame {self.index} ({self.name})"

    def intrinsics(self, width: int, height: int) -> np.ndarray:
        """K [3, 3] float64 in the project's convention (pixel centres at integers) for this
        frame's image, which is width × height pixels. UserError when the frame's w, h say
        another size, or when nothing gives a focal length."""
        cam = self.camera
        if ("w" in cam and int(cam["w"]) != width) or ("h" in cam and int(cam["h"]) != height):
            raise UserError(f"{self.where}: the image is {width}x{height} but its intrinsics "
                            f"are for w, h = {cam.get('w', width):g}x{cam.get('h', height):g}")
        fx = cam.get("fl_x")
        fy = cam.get("fl_y")
        if fx is None and "camera_angle_x" in cam:
            fx = 0.5 * width / math.tan(0.5 * cam["camera_angle_x"])
        if fy is None and "camera_angle_y" in cam:
            fy = 0.5 * height / math.tan(0.5 * cam["camera_angle_y"])
        if fx is None and fy is None:
            raise UserError(f"{self.where}: no focal length (give fl_x, fl_y, camera_angle_x "
                            f"or camera_angle_y)")
        fx = fy if fx is None else fx
        fy = fx if fy is None else fy
        cx = cam.get("cx", 0.5 * width)
        cy = cam.get("cy", 0.5 * height)
        return from_file_intrinsics([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass
class TransformsSplit:
    """The frames of one split (or several joined with "+") and what the files say of bounds."""

    kind: str
    """"nerf_synthetic" (a folder of transforms_{split}.json) or "transforms" (one file)."""
    split: str
    sources: list[Path]
    frames: list[FrameSpec]
    box: tuple[np.ndarray, float] | None = None
    """(centre [3], half side) of the scene box in the file's frame when the file gives one
    (instant-ngp keys), else None."""


# ---------------------------------------------------------------------------------------------
# which files, which split


def is_transforms_source(path: str | os.PathLike) -> bool:
    """Whether `path` is a folder with transforms json files or such a json file itself."""
    path = Path(path)
    if path.is_dir():
        return (path / SINGLE_FILE).is_file() or any(path.glob(SPLIT_FILE.format("*")))
    return path.suffix == ".json" and path.name.startswith("transforms")


def available_splits(path: str | os.PathLike) -> list[str]:
    """Split names `read_split` accepts for `path` (besides "a+b" joins of them)."""
    kind, files = _layout(Path(path))
    if kind == "nerf_synthetic":
        return sorted(files)
    meta = _read_json(files[ALL])
    return [ALL] + [s for s in ("train", "val", "test") if f"{s}_filenames" in meta]


def default_split(path: str | os.PathLike, purpose: str = "train") -> str:
    """The split to use when none is asked for: the only one when there is one (a
    transforms_<split>.json given by name, a transforms.json without split lists: "all"),
    else `purpose` ("train" or "test"), else "all" where the data has it."""
    splits = available_splits(path)
    if len(splits) == 1:
        return splits[0]
    return purpose if purpose in splits else ALL if ALL in splits else purpose


def read_split(path: str | os.PathLike, split: str | None = None,
               purpose: str = "train") -> TransformsSplit:
    """The validated frames of `split` of a nerf_synthetic folder or a transforms.json.

    path: a folder (with transforms_{split}.json files, or with transforms.json) or one json.
    split: "train", "val", "test", "all" (every frame of a transforms.json) or a join such as
        "train+val"; None: `default_split(path, purpose)`. A transforms_{split}.json given by
        name is that split alone.
    Images are not read here; `FrameSpec.image_path` exists and has an image suffix.
    """
    path = Path(path)
    kind, files = _layout(path)
    if split is None:
        split = default_split(path, purpose)
    names = [s.strip() for s in str(split).split("+")]
    if not all(names) or len(set(names)) != len(names):
        raise UserError(f"--split must name splits joined by '+', got {split!r}")
    frames, sources, box = [], [], None
    for name in names:
        if kind == "nerf_synthetic":
            if name not in files:
                raise UserError(f"{path}: no {SPLIT_FILE.format(name)} (splits here: "
                                f"{', '.join(sorted(files))})")
            source = files[name]
            chosen = _frames(source, _read_json(source))
        else:
            source = files[ALL]
            meta = _read_json(source)
            chosen = _frames(source, meta)
            if name != ALL:
                chosen = _split_subset(source, meta, name, chosen)
            box = _ngp_box(source, meta)
        if not chosen:
            raise UserError(f"{source}: split {name!r} has no frames")
        frames += chosen
        sources.append(source)
    return TransformsSplit(kind=kind, split="+".join(names), sources=sources, frames=frames,
                           box=box)


def read_lenses(path: str | os.PathLike) -> tuple[Path, dict, list[FrameSpec]]:
    """(the transforms.json, its contents, every frame) of a nerfstudio / instant-ngp file,
    each FrameSpec.camera holding its camera_model and distortion keys too, for
    `nerf-train undistort`; a nerf_synthetic folder (pinhole renders) is refused."""
    path = Path(path)
    kind, files = _layout(path)
    if kind != "transforms":
        raise UserError(f"{path}: a nerf_synthetic scene (transforms_<split>.json): its renders "
                        f"have no lens distortion to undistort")
    meta = _read_json(files[ALL])
    return files[ALL], meta, _frames(files[ALL], meta, lens=True)


def downscaled_path(image_path: Path, factor: int) -> Path:
    """Where nerfstudio keeps an image `factor` times smaller (ns-process-data writes them;
    its dataparser's downscale_factor reads them): in the folder beside the image's, named
    with "_<factor>" (images/frame_1.png -> images_2/frame_1.png)."""
    image_path = Path(image_path)
    return image_path.parent.parent / f"{image_path.parent.name}_{factor}" / image_path.name


def _layout(path: Path) -> tuple[str, dict[str, Path]]:
    """("nerf_synthetic", {split: json}) or ("transforms", {"all": json})."""
    if path.is_dir():
        if (path / SINGLE_FILE).is_file():
            return "transforms", {ALL: path / SINGLE_FILE}
        files = {p.stem[len("transforms_"):]: p for p in sorted(path.glob(SPLIT_FILE.format("*")))}
        if not files:
            contents = "empty folder" if not any(path.iterdir()) else "folder"
            raise UserError(f"{path}: no transforms_train.json or transforms.json in {contents} "
                            f"(not a nerf_synthetic or nerfstudio scene), no poses_bounds.npy "
                            f"(LLFF) and no sparse/0/ (COLMAP)")
        return "nerf_synthetic", files
    if not path.is_file():
        raise UserError(f"{path}: no such file or folder")
    if path.name.startswith("transforms_") and path.suffix == ".json":
        return "nerf_synthetic", {path.stem[len("transforms_"):]: path}
    return "transforms", {ALL: path}


def _read_json(path: Path) -> dict:
    meta = read_json(path, "a transforms file")
    if not isinstance(meta.get("frames"), list):
        raise UserError(f"{path}: needs a 'frames' list")
    if not meta["frames"]:
        raise UserError(f"{path}: 'frames' is empty")
    return meta


def _split_subset(source: Path, meta: dict, split: str, frames: list[FrameSpec]):
    """The frames nerfstudio's `{split}_filenames` list, in the frames' order."""
    key = f"{split}_filenames"
    if key not in meta:
        present = [s for s in ("train", "val", "test") if f"{s}_filenames" in meta]
        raise UserError(f"{source}: no {split!r} split (the file lists "
                        f"{', '.join(f'{s}_filenames' for s in present) or 'no split'}; "
                        f"splits here: {', '.join([ALL] + present)})")
    listed = meta[key]
    if not isinstance(listed, list) or not all(isinstance(p, str) for p in listed):
        raise UserError(f"{source}: '{key}' must be a list of file paths")
    by_path = {f.image_path.resolve(): f for f in frames}
    wanted = set()
    for file_path in listed:
        resolved = [p.resolve() for p in _candidates(source.parent, file_path)]
        found = [p for p in resolved if p in by_path]
        if not found:
            raise UserError(f"{source}: '{key}' lists {file_path!r}, which no frame has")
        wanted.add(found[0])
    return [f for f in frames if f.image_path.resolve() in wanted]


# ---------------------------------------------------------------------------------------------
# frames


def _frames(source: Path, meta: dict, lens: bool = False) -> list[FrameSpec]:
    """Every frame of one json, validated (pose, intrinsic keys, image file present); lens:
    the distortion too (`read_lenses`)."""
    top = _camera_keys(source, meta, "", lens)
    frames = []
    for index, frame in enumerate(meta["frames"]):
        where = f"frame {index}"
        if not isinstance(frame, dict):
            raise UserError(f"{source}: {where} is not an object")
        for key in ("file_path", "transform_matrix"):
            if key not in frame:
                raise UserError(f"{source}: {where} needs '{key}'")
        if not isinstance(frame["file_path"], str) or not frame["file_path"].strip():
            raise UserError(f"{source}: {where} 'file_path' must be a non-empty string")
        try:
            matrix = np.asarray(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise UserError(f"{source}: {where} transform_matrix is not a 4x4 matrix of "
                            f"numbers") from None
        if matrix.shape not in ((4, 4), (3, 4)):
            raise UserError(f"{source}: {where} transform_matrix must be 4x4, got shape "
                            f"{list(matrix.shape)}")
        pose = check_poses(f"{source}: {where}", matrix[None])[0] @ GL_TO_CV
        camera = {**top, **_camera_keys(source, frame, f"{where} ", lens)}
        name = _view_name(frame["file_path"])
        frames.append(FrameSpec(source=source, index=index, name=name,
                                image_path=_image_path(source.parent, frame["file_path"], source,
                                                       where),
                                pose=pose, camera=camera))
    return frames


def _camera_keys(source: Path, entry: dict, where: str, lens: bool = False) -> dict:
    """The validated intrinsic keys of a top level or a frame (`where`: "" or "frame i ");
    lens: its camera_model and distortion keys too, of any LENS_MODELS (`read_lenses`)."""
    model = entry.get("camera_model")
    models = LENS_MODELS if lens else PINHOLE_MODELS
    if model is not None and model not in models:
        raise UserError(f"{source}: {where}camera_model {model!r} is not supported (only "
                        f"{', '.join(models)}"
                        + ("" if lens else ": pinhole cameras without distortion") + ")")
    if entry.get("is_fisheye"):
        raise UserError(f"{source}: {where}is_fisheye is true: only pinhole cameras are "
                        f"supported")
    camera = {} if model is None or not lens else {"camera_model": model}
    for key in DISTORTION_KEYS:
        if key not in entry:
            continue
        value = _number(source, entry[key], key, where)
        if lens:
            camera[key] = value
        elif value != 0.0:
            raise UserError(f"{source}: {where}distortion {key} = {entry[key]!r} is not 0: "
                            f"undistort the images first: nerf-train undistort {source} "
                            f"--out NEW_DIR")
    for key in INTRINSIC_KEYS:
        if key not in entry:
            continue
        value = _number(source, entry[key], key, where)
        if key in ("w", "h"):
            if value != int(value) or value < 1:
                raise UserError(f"{source}: {where}'{key}' must be a positive integer, got "
                                f"{entry[key]!r}")
        elif key.startswith("camera_angle"):
            if not 0.0 < value < math.pi:
                raise UserError(f"{source}: {where}'{key}' must be in (0, π) radians, got "
                                f"{entry[key]!r}")
        elif key.startswith("fl_") and value <= 0:
            raise UserError(f"{source}: {where}'{key}' must be > 0, got {entry[key]!r}")
        camera[key] = value
    return camera


def _number(source: Path, value, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{source}: {where}'{key}' must be a finite number, got {value!r}")
    return float(value)


def _view_name(file_path: str) -> str:
    name = file_path.replace("\\", "/")
    while name.startswith("./"):
        name = name[2:]
    stem, dot, suffix = name.rpartition(".")
    if dot and "." + suffix.lower() in IMAGE_SUFFIXES and "/" not in suffix:
        name = stem
    return name


def _image_path(folder: Path, file_path: str, source: Path, where: str) -> Path:
    """The image a file_path names (`_candidates`); UserError naming `where` if none exists."""
    tried = _candidates(folder, file_path)
    for path in tried:
        if path.is_file():
            return path
    raise UserError(f"{source}: {where} ({file_path}): missing image {tried[0]}"
                    + (" (nor .jpg, .jpeg)" if len(tried) > 1 else ""))


def _candidates(folder: Path, file_path: str) -> list[Path]:
    """file_path as given when it has an image suffix, else file_path + .png / .jpg / .jpeg
    in that order (nerf_synthetic's paths have no suffix)."""
    candidate = folder / file_path.replace("\\", "/")
    if candidate.suffix.lower() in IMAGE_SUFFIXES:
        return [candidate]
    return [candidate.with_name(candidate.name + suffix) for suffix in IMAGE_SUFFIXES]


def _ngp_box(source: Path, meta: dict) -> tuple[np.ndarray, float] | None:
    """instant-ngp's box in the file's frame (module docstring), or None without its keys."""
    if not any(key in meta for key in ("aabb", "scale", "offset", "aabb_scale")):
        return None
    scale = _number(source, meta.get("scale", NGP_SCALE), "scale", "")
    offset = meta.get("offset", NGP_OFFSET)
    offset = [offset] * 3 if not isinstance(offset, list) else offset
    if len(offset) != 3:
        raise UserError(f"{source}: 'offset' must be a number or 3 numbers, got {offset!r}")
    offset = np.array([_number(source, v, "offset", "") for v in offset])
    if "aabb" in meta:
        try:
            aabb = np.asarray(meta["aabb"], dtype=np.float64)
        except (TypeError, ValueError):
            aabb = np.zeros(0)
        if aabb.shape != (2, 3) or not np.isfinite(aabb).all():
            raise UserError(f"{source}: 'aabb' must be [[min x, y, z], [max x, y, z]]")
        scale = 1.0 / max(float(np.abs(aabb[1] - aabb[0]).max()), 1e-6)
        offset = 0.5 - 0.5 * (aabb[0] + aabb[1]) * scale
    aabb_scale = _number(source, meta.get("aabb_scale", NGP_AABB_SCALE), "aabb_scale", "")
    if scale <= 0 or aabb_scale <= 0:
        raise UserError(f"{source}: 'scale' and 'aabb_scale' must be > 0")
    return (0.5 - offset) / scale, aabb_scale / (2.0 * scale)


# ---------------------------------------------------------------------------------------------
# bounds


@dataclass
class Bounds:
    near: float
    far: float
    center: np.ndarray
    """[3] the scene box's centre."""
    radius: float
    """Half side of the scene box (the sphere of this radius lies inside it)."""


def derive_bounds(poses, intrinsics, sizes, box: tuple[np.ndarray, float] | None = None
                  ) -> Bounds:
    """near/far and the scene box of a transforms.json from its cameras (or its instant-ngp box).

    poses [N, 4, 4] OpenCV c2w; intrinsics [N, 3, 3] (pixel centres at integers); sizes [N]
    of (H, W). The rule, with d_i the distance of camera i from the centre c:

      - a box given (instant-ngp keys): c and the half side h are its own; near/far bound
        the sphere through the box's corners, R = h·√3: near = max(0, min d_i − R),
        far = max d_i + R;
      - else c = the point closest to every optical axis (`scene.look_at_point`; when the
        axes are nearly parallel, the cameras moved forward by their spread: the largest
        distance of a camera from their mean, or 1), and the radius is
        r = median_i d_i·sin θ_i, θ_i the half angle of camera i's view cone through its
        image's farthest corner: the sphere whose silhouette just holds the whole image when
        camera i looks at c, i.e. what a capture that frames its object can see in full;
        near = max(0, min d_i − r), far = max d_i + r, h = r.
    On the nerf_synthetic cameras (radius 4.03, 0.69 rad) the rule gives near 2.2, far 5.9
    and r 1.8, about the 2 / 6 those scenes are rendered with.
    """
    poses = np.asarray(poses, np.float64)
    centres = poses[:, :3, 3]
    if box is not None:
        center, half = np.asarray(box[0], np.float64), float(box[1])
        distances = np.linalg.norm(centres - center, axis=1)
        reach = half * math.sqrt(3.0)
        return Bounds(near=max(0.0, float(distances.min()) - reach),
                      far=float(distances.max()) + reach, center=center, radius=half)
    spread = float(np.linalg.norm(centres - centres.mean(axis=0), axis=1).max()) or 1.0
    center = look_at_point(poses, spread)
    distances = np.linalg.norm(centres - center, axis=1)
    radii = []
    for K, (H, W), d in zip(np.asarray(intrinsics, np.float64), sizes, distances):
        corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5]])
        tangent = np.hypot((corners[:, 0] - K[0, 2]) / K[0, 0],
                           (corners[:, 1] - K[1, 2]) / K[1, 1]).max()
        radii.append(d * math.sin(math.atan(tangent)))
    radius = float(np.median(radii))
    if not radius > 0:
        raise UserError("the cameras all sit at one point: no scene bounds follow from them")
    return Bounds(near=max(0.0, float(distances.min()) - radius),
                  far=float(distances.max()) + radius, center=center, radius=radius)

"""The metadata contract of a nerf-onnx `model.onnx`: built by the exporter, decoded and validated
by every reader. Each value in the file's `metadata_props` is JSON text.

Graph (the exporter writes it, `runtime.OnnxModel` checks it; `n` is dynamic, any n >= 1):

    scene kinds ("nerf", "fast"):  points [n, 3], directions [n, 3] float32
                                   -> rgb [n, 3] in (0, 1), sigma [n, 1] raw density (no ReLU)
                                   directions are raw (any length): the graph normalises them
    "image":                       coords [n, 2] float32 in [0, 1] -> rgb [n, 3]

Keys:

    key               kinds   value
    nerf_onnx_format  all     FORMAT_VERSION
    kind              all     "nerf", "fast", "image"
    model_config      all     the checkpoint's model_config dict (rebuilds the module)
    encoding          all     scene: {"pos_frequencies": Lx, "dir_frequencies": Ld} where the
                              model has them; image: {"num_frequencies": L}
    height, width     all     pixels of a training view (image: of the fitted image)
    producer          all     "nerf-onnx <version>"
    opset             all     default-domain opset of the graph (int)
    iteration         all     training iterations of the checkpoint (int or null)
    near, far         scene   sampling bounds along the un-normalised ray direction, 0 <= near < far
    n_samples         scene   samples per ray to render the model with: its training samples ×
                              the preset's render_oversampling (the fast preset: 2; default 64)
    intrinsics        scene   K [3][3], pixel centres at integer coordinates (a file's cx − ½)
    poses             scene   training cameras [N][4][4], camera-to-world, OpenCV axes, in the
                              world frame the model was trained in
    scene_center      scene   [3] centre of the scene, where the orbit camera looks
    scene_radius      scene   radius of the sphere around scene_center that holds the scene
                              (default: `conventions.scene_radius` of the training cameras)
    background        scene   [3] colour behind the scene (default black)
    test_psnr         scene   metrics["test_psnr"] in dB, or null
    occupancy         scene   optional: the occupancy bitfield (`occupancy.py`)
    data_from_world   scene   [4][4] similarity from the model's world frame to the data file's
                              (the loader's scale and offset undone; default the identity):
                              `conventions.to_data_frame`
    scene_model       scene   how rays and samples are warped: {"kind": "object"},
                              {"kind": "forward", "ndc_scale", "near_plane"} (near, far then
                              the NDC rays') or {"kind": "unbounded"} (samples contracted)
                              (export/format/scene_model.py; absent: object)
    image_size        image   [H, W]
    psnr              image   metrics["psnr"] in dB, or null
"""

from __future__ import annotations

import functools
import importlib.metadata
import json
import math
from pathlib import Path

import numpy as np

from export.format.conventions import scene_radius
from export.format.errors import UserError
from export.format.scene_model import SceneModel

FORMAT_VERSION = 1



@functools.cache
def producer() -> str:
    """What checkpoints and models record as their producer: "nerf-onnx <version>", the version
    from pyproject.toml through the installed package's metadata. Looked up on first use, not at
    import: importlib.metadata costs ~60 ms (measured), which every viewer start would pay."""
    try:
        return f"nerf-onnx {importlib.metadata.version('nerf-onnx')}"
    except importlib.metadata.PackageNotFoundError:  # a source tree that was not installed
        return "nerf-onnx (not installed)"
"""`nerf_onnx_format` this reader understands; bump it when the contract changes."""

IMAGE_KIND = "image"
SCENE_KINDS: tuple[str, ...] = ("nerf", "fast")
"""Scene kinds share one graph signature (points, directions -> rgb, sigma). Every scene kind of
`train.checkpoint.MODEL_KINDS` must be listed here (a test checks)."""

IMAGE_INPUTS, IMAGE_OUTPUTS = ("coords",), ("rgb",)
SCENE_INPUTS, SCENE_OUTPUTS = ("points", "directions"), ("rgb", "sigma")

COMMON_KEYS = ("nerf_onnx_format", "kind", "model_config", "encoding", "height", "width",
               "producer", "opset")
SCENE_KEYS = COMMON_KEYS + ("near", "far", "n_samples", "intrinsics", "poses", "scene_center",
                            "scene_radius", "background", "test_psnr")
IMAGE_KEYS = COMMON_KEYS + ("image_size", "psnr")
DEFAULT_N_SAMPLES = 64

SHAPES = {
    "intrinsics": (3, 3),
    "poses": (None, 4, 4),
    "scene_center": (3,),
    "background": (3,),
    "image_size": (2,),
    "data_from_world": (4, 4),
}
"""Shapes of the array-valued keys (None = any length)."""


def graph_names(kind: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(input names, output names) of the graph for `kind`."""
    return (IMAGE_INPUTS, IMAGE_OUTPUTS) if kind == IMAGE_KIND else (SCENE_INPUTS, SCENE_OUTPUTS)


def _array(value, name: str, source: str, shape: tuple | None = None) -> np.ndarray:
    """value as a finite float64 array of `shape`; UserError naming `source` and `name`."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"{source}: {name!r} is not numeric") from None
    if shape is not None and (array.ndim != len(shape) or any(
            want is not None and want != got for want, got in zip(shape, array.shape))):
        want = "×".join(str(s or "N") for s in shape)
        raise UserError(f"{source}: {name!r} should have shape {want}, got {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise UserError(f"{source}: {name!r} has non-finite values")
    return array


def _integer(value, name: str, source: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer)) \
            or not math.isfinite(value) or int(value) != value or value < minimum:
        raise UserError(f"{source}: {name!r} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _number(value, name: str, source: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value):
        raise UserError(f"{source}: {name!r} must be a finite number, got {value!r}")
    return float(value)


def _metric(metrics: dict | None, key: str) -> float | None:
    value = (metrics or {}).get(key)
    return None if value is None or not math.isfinite(float(value)) else float(value)


def build_metadata(kind: str, model_config: dict, render_config: dict,
                   metrics: dict | None = None, *, opset: int | None = None,
                   iteration: int | None = None, occupancy: dict | None = None,
                   source: str = "render_config") -> dict:
    """The metadata dict (module docstring) from a checkpoint's configs, validated as a reader
    validates it; UserError naming `source` when a render_config field is missing or malformed.
    opset is None until the graph exists (the exporter fills it in)."""
    render_config = dict(render_config or {})
    metadata = {"nerf_onnx_format": FORMAT_VERSION, "kind": kind,
                "model_config": dict(model_config), "producer": producer(), "opset": opset,
                "iteration": None if iteration is None else int(iteration)}
    if kind == IMAGE_KIND:
        size = render_config.get("image_size")
        if size is None and {"height", "width"} <= set(render_config):
            size = [render_config["height"], render_config["width"]]
        if size is None:
            raise UserError(f"{source}: render_config lacks image_size [H, W]")
        H, W = (int(v) for v in _array(size, "image_size", source, (2,)))
        metadata.update(encoding={"num_frequencies": int(model_config["num_frequencies"])},
                        height=H, width=W, image_size=[H, W], psnr=_metric(metrics, "psnr"))
    else:
        missing = [k for k in ("near", "far", "height", "width", "intrinsics", "poses")
                   if render_config.get(k) is None]
        if missing:
            raise UserError(f"{source}: render_config lacks {', '.join(missing)} "
                            "(the viewer needs them)")
        poses = _array(render_config["poses"], "poses", source, (None, 4, 4))
        center = _array(render_config.get("scene_center", [0.0, 0.0, 0.0]), "scene_center",
                        source, (3,))
        near, far = float(render_config["near"]), float(render_config["far"])
        radius = render_config.get("scene_radius")
        if radius is None and len(poses) and math.isfinite(near) and math.isfinite(far):
            radius = scene_radius(poses[:, :3, 3], center, near, far)
        metadata.update(
            encoding={k: int(model_config[k]) for k in ("pos_frequencies", "dir_frequencies")
                      if k in model_config},
            height=render_config["height"], width=render_config["width"], near=near, far=far,
            n_samples=render_config.get("n_samples") or DEFAULT_N_SAMPLES,
            intrinsics=render_config["intrinsics"], poses=poses.tolist(),
            scene_center=center.tolist(), scene_radius=radius,
            background=render_config.get("background", [0.0, 0.0, 0.0]),
            data_from_world=render_config.get("data_from_world", np.eye(4).tolist()),
            scene_model=render_config.get("scene_model", SceneModel().to_dict()),
            test_psnr=_metric(metrics, "test_psnr"))
        if occupancy is not None:
            metadata["occupancy"] = occupancy
    return validate(metadata, source)


def validate(metadata: dict, source: str) -> dict:
    """Check every value a reader relies on; UserError (one line naming `source` and the key)
    if one is missing or out of range. Returns `metadata` with numbers normalised (ints, floats,
    nested lists)."""
    version = metadata.get("nerf_onnx_format")
    if version != FORMAT_VERSION:
        raise UserError(f"{source}: nerf_onnx_format {version!r} is not supported by this "
                        f"reader (it reads {FORMAT_VERSION})")
    kind = metadata.get("kind")
    if kind != IMAGE_KIND and kind not in SCENE_KINDS:
        known = ", ".join((IMAGE_KIND, *SCENE_KINDS))
        raise UserError(f"{source}: unknown model kind {kind!r} (known: {known})")
    required = IMAGE_KEYS if kind == IMAGE_KIND else SCENE_KEYS
    missing = [key for key in required if key not in metadata and key != "opset"]
    if missing:
        raise UserError(f"{source}: nerf-onnx metadata lacks {', '.join(missing)}")
    if not isinstance(metadata["model_config"], dict):
        raise UserError(f"{source}: 'model_config' must be a JSON object")
    for key in ("height", "width"):
        metadata[key] = _integer(metadata[key], key, source)
    for key, shape in SHAPES.items():
        if key in metadata:
            metadata[key] = _array(metadata[key], key, source, shape).tolist()
    if kind == IMAGE_KIND:
        metadata["image_size"] = [_integer(v, "image_size", source) for v in metadata["image_size"]]
        return metadata
    metadata["n_samples"] = _integer(metadata["n_samples"], "n_samples", source)
    near = metadata["near"] = _number(metadata["near"], "near", source)
    far = metadata["far"] = _number(metadata["far"], "far", source)
    if not 0 <= near < far:
        raise UserError(f"{source}: needs 0 <= near < far, got near {near}, far {far}")
    if not metadata["poses"]:
        raise UserError(f"{source}: 'poses' is empty: a scene needs a training camera")
    radius = metadata["scene_radius"] = _number(metadata["scene_radius"], "scene_radius", source)
    if radius <= 0:
        raise UserError(f"{source}: 'scene_radius' must be > 0, got {radius}")
    K = np.asarray(metadata["intrinsics"])
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise UserError(f"{source}: 'intrinsics' needs fx, fy > 0")
    if not all(0.0 <= c <= 1.0 for c in metadata["background"]):
        raise UserError(f"{source}: 'background' must be 3 numbers in [0, 1]")
    metadata.setdefault("data_from_world", np.eye(4).tolist())  # files before the key: identity
    T = np.asarray(metadata["data_from_world"])
    if abs(np.linalg.det(T[:3, :3])) < 1e-12 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise UserError(f"{source}: 'data_from_world' must be an invertible similarity with "
                        f"bottom row 0 0 0 1")
    # files from before the key hold objects; a reader gets the checked, normalised dict
    metadata["scene_model"] = SceneModel.from_dict(metadata.get("scene_model"), source).to_dict()
    return metadata


def encode(metadata: dict) -> dict[str, str]:
    """metadata -> the file's metadata_props (key -> JSON text)."""
    return {key: json.dumps(value) for key, value in metadata.items()}


def decode(props: dict[str, str], source: str | Path) -> dict:
    """A file's metadata_props -> the validated metadata dict; UserError naming `source`."""
    source = str(source)
    if "nerf_onnx_format" not in props:
        raise UserError(f"{source}: not a nerf-onnx model (no nerf_onnx_format metadata)")
    metadata = {}
    for key, text in props.items():
        try:
            metadata[key] = json.loads(text)
        except json.JSONDecodeError:
            if key in SCENE_KEYS or key in IMAGE_KEYS or key == "occupancy":
                raise UserError(f"{source}: metadata {key!r} is not JSON ({text[:40]!r})") from None
            metadata[key] = text  # someone else's property: keep it as text
    return validate(metadata, source)

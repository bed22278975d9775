"""checkpoint.pt -> model.onnx: the graph the viewer runs and the metadata it reads (torch side).

Graph (dynamo exporter, weights embedded, no external data file; `n` is a dynamic dimension
named "n", any n >= 1):

    scene kinds ("nerf", and any later MODEL_KINDS entry with the same `forward_raw`):
        points [n, 3], directions [n, 3] float32 -> rgb [n, 3] in (0, 1), sigma [n, 1]
        directions are raw (any length): normalisation and positional encoding are in the graph;
        sigma is the raw density, before the ReLU that compositing applies.
    "image":
        coords [n, 2] float32 in [0, 1] -> rgb [n, 3]          (ImageMLP.forward_coords)

Metadata (`metadata_props`; every value is JSON text — json.loads it; `export.runtime` does):

    key               kinds   value
    nerf_onnx_format  all     1 (export.runtime.FORMAT_VERSION)
    kind              all     "nerf", "image", ...
    model_config      all     the checkpoint's model_config dict (rebuilds the module)
    encoding          all     scene: {"pos_frequencies": Lx, "dir_frequencies": Ld};
                              image: {"num_frequencies": L} (copied from model_config)
    height, width     all     pixels of a training view (image: of the fitted image)
    producer          all     "nerf-onnx <version>"
    opset             all     default-domain opset of the graph (int)
    iteration         all     training iterations of the checkpoint (int or null)
    near, far         scene   sampling bounds along the un-normalised ray direction
    n_samples         scene   samples per ray the model was trained with (default 64)
    intrinsics        scene   K [3][3], pixel centres at integer coordinates (a Blender file's cx − ½)
    poses             scene   training cameras [N][4][4], camera-to-world, OpenCV axes
    scene_center      scene   [3] centre of the scene, where the orbit camera looks
                              (default [0, 0, 0])
    scene_radius      scene   radius of the sphere around scene_center that holds the scene
                              (default from the poses, as train.data's scene_bounds does: the
                              largest r with near <= |camera − centre| ∓ r <= far for every
                              training camera; (far − near)/2 if there is none)
    background        scene   [3] colour behind the scene (default black [0, 0, 0])
    test_psnr         scene   metrics["test_psnr"] in dB, or null
    image_size        image   [H, W]
    psnr              image   metrics["psnr"] in dB, or null

near, far, height, width, intrinsics and poses have no default: a scene checkpoint without them
is refused. `export.runtime` holds the key lists (SCENE_KEYS, IMAGE_KEYS) and validates them.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from export import runtime
from export.files import UserError, atomic_path
from train import __version__
from train.checkpoint import MODEL_KINDS, build_model, load_checkpoint

DEFAULT_N_SAMPLES = 64
PARITY_ATOL = 1e-5
PARITY_RTOL = 1e-5
EXAMPLE_ROWS = 8
"""Rows of the example inputs that torch.export traces with. Any n works (torch 2.13 does not
specialise n = 1), but n is kept away from 0/1 and from the static widths 2 and 3."""


class SceneGraph(nn.Module):
    """points, directions [n, 3] -> rgb [n, 3], sigma [n, 1]: a scene model's `forward_raw`."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, points: torch.Tensor, directions: torch.Tensor):
        rgb, sigma = self.model.forward_raw(points, directions)
        return rgb, sigma.reshape(-1, 1)  # [n] or [n, 1] -> [n, 1]


class ImageGraph(nn.Module):
    """coords [n, 2] -> rgb [n, 3]: the image model's `forward_coords`."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, coords: torch.Tensor) -> torch.Tensor:
        return self.model.forward_coords(coords)


def graph_module(model: nn.Module, kind: str) -> nn.Module:
    """The module that is exported for `kind`: ImageGraph for "image", SceneGraph otherwise.

    Works on a CPU float32 eval copy, so the caller's model is left as it was.
    """
    if kind not in MODEL_KINDS:
        known = ", ".join(sorted(MODEL_KINDS))
        raise UserError(f"unknown model kind {kind!r} (known: {known})")
    needed = "forward_coords" if kind == runtime.IMAGE_KIND else "forward_raw"
    if not hasattr(model, needed):
        raise UserError(f"{type(model).__name__} has no {needed}(): cannot export kind {kind!r}")
    model = copy.deepcopy(model).to(device="cpu", dtype=torch.float32).eval()
    return ImageGraph(model) if kind == runtime.IMAGE_KIND else SceneGraph(model)


def _as_list(value, name: str, source: str, shape: tuple | None = None) -> list:
    array = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value,
                       dtype=np.float64)
    if shape is not None and (array.ndim != len(shape) or any(
            want is not None and want != got for want, got in zip(shape, array.shape))):
        want = "×".join(str(s or "N") for s in shape)
        raise UserError(f"{source}: render_config {name!r} should be {want}, "
                        f"got {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise UserError(f"{source}: render_config {name!r} has non-finite values")
    return array.tolist()


def _metric(metrics: dict, key: str) -> float | None:
    value = (metrics or {}).get(key)
    return None if value is None or not math.isfinite(float(value)) else float(value)


def build_metadata(
    kind: str,
    model_config: dict,
    render_config: dict,
    metrics: dict | None = None,
    opset: int | None = None,
    *,
    iteration: int | None = None,
    source: str = "render_config",
) -> dict:
    """The metadata dict (module docstring) from a checkpoint's configs; UserError naming
    `source` when a required render_config field is missing or malformed.

    opset is None until the graph exists (`export_model` fills it in).
    """
    render_config = dict(render_config or {})
    common = {
        "nerf_onnx_format": runtime.FORMAT_VERSION,
        "kind": kind,
        "model_config": dict(model_config),
    }
    tail = {
        "producer": f"nerf-onnx {__version__}",
        "opset": opset,
        "iteration": None if iteration is None else int(iteration),
    }
    if kind == runtime.IMAGE_KIND:
        size = render_config.get("image_size")
        if size is None and {"height", "width"} <= set(render_config):
            size = [render_config["height"], render_config["width"]]
        if size is None:
            raise UserError(f"{source}: render_config lacks image_size [H, W]")
        H, W = (int(v) for v in _as_list(size, "image_size", source, (2,)))
        return {
            **common,
            "encoding": {"num_frequencies": int(model_config["num_frequencies"])},
            "height": H, "width": W, "image_size": [H, W],
            "psnr": _metric(metrics, "psnr"),
            **tail,
        }

    missing = [k for k in ("near", "far", "height", "width", "intrinsics", "poses")
               if render_config.get(k) is None]
    if missing:
        raise UserError(f"{source}: render_config lacks {', '.join(missing)} "
                        "(the viewer needs them)")
    near, far = float(render_config["near"]), float(render_config["far"])
    if not 0 <= near < far:
        raise UserError(f"{source}: render_config needs 0 <= near < far, got {near}, {far}")
    poses = _as_list(render_config["poses"], "poses", source, (None, 4, 4))
    if not poses:
        raise UserError(f"{source}: render_config 'poses' is empty")
    center = _as_list(render_config.get("scene_center", [0.0, 0.0, 0.0]), "scene_center",
                      source, (3,))
    radius = render_config.get("scene_radius")
    if radius is None:  # the sphere every training camera sees between near and far
        distances = np.linalg.norm(np.asarray(poses)[:, :3, 3] - np.asarray(center), axis=-1)
        radius = float(np.min(np.minimum(distances - near, far - distances)))
        if radius <= 0:
            radius = (far - near) / 2
    encoding = {k: int(model_config[k]) for k in ("pos_frequencies", "dir_frequencies")
                if k in model_config}
    return {
        **common,
        "encoding": encoding,
        "height": int(render_config["height"]),
        "width": int(render_config["width"]),
        "near": near,
        "far": far,
        "n_samples": int(render_config.get("n_samples") or DEFAULT_N_SAMPLES),
        "intrinsics": _as_list(render_config["intrinsics"], "intrinsics", source, (3, 3)),
        "poses": poses,
        "scene_center": center,
        "scene_radius": float(radius),
        "background": _as_list(render_config.get("background", [0.0, 0.0, 0.0]), "background",
                               source, (3,)),
        "test_psnr": _metric(metrics, "test_psnr"),
        **tail,
    }


def _require_exporter():
    try:
        import onnx
        import onnxscript  # noqa: F401  (torch's dynamo exporter needs it)
    except ImportError as error:
        raise UserError(f"ONNX export needs onnx and onnxscript: pip install onnx onnxscript "
                        f"({error})") from None
    return onnx


@contextlib.contextmanager
def _quiet_exporter():
    """Silence the dynamo exporter's chatter (progress lines, "torchvision is not installed",
    FutureWarnings, the version converter's logged tracebacks): what the CLI prints is ours.
    Real failures still raise."""
    names = ("torch.onnx", "torch.export", "torch._export", "torch.fx", "onnxscript", "onnx_ir")
    loggers = [logging.getLogger(name) for name in names]
    levels = [logger.level for logger in loggers]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for logger in loggers:
            logger.setLevel(logging.ERROR)
        try:
            yield
        finally:
            for logger, level in zip(loggers, levels):
                logger.setLevel(level)


def export_graph(model: nn.Module, kind: str, opset: int | None = None):
    """The ONNX ModelProto (no metadata yet) of `model`'s graph for `kind`.

    torch.onnx.export(dynamo=True) with one Dim "n" on every input's first axis and
    optimize=True (onnxscript folds the encoding's constant frequencies and drops the
    Shape/Range/Cast scaffolding: 46 nodes instead of 86 for the NeRF MLP). No `f=` is passed:
    with a path the exporter writes weights to a side `.data` file by default.
    """
    onnx = _require_exporter()
    module = graph_module(model, kind)
    if kind == runtime.IMAGE_KIND:
        names, outputs, widths = runtime.IMAGE_INPUTS, runtime.IMAGE_OUTPUTS, (2,)
    else:
        names, outputs, widths = runtime.SCENE_INPUTS, runtime.SCENE_OUTPUTS, (3, 3)
    generator = torch.Generator().manual_seed(0)
    example = tuple(torch.rand(EXAMPLE_ROWS, w, generator=generator) + 0.1 for w in widths)
    rows = torch.export.Dim("n", min=1)
    with _quiet_exporter(), torch.no_grad():
        program = torch.onnx.export(
            module, example, dynamo=True, input_names=list(names), output_names=list(outputs),
            dynamic_shapes={name: {0: rows} for name in names}, opset_version=opset,
            optimize=True, verbose=False,
        )
    proto = program.model_proto
    actual = graph_opset(proto)
    if opset is not None and actual != opset:
        # the exporter silently keeps opset 18 when it cannot convert down (or up) to a request
        raise UserError(f"cannot export at opset {opset}: the exporter produced opset {actual} "
                        f"(use 18..{onnx.defs.onnx_opset_version()})")
    return proto


def graph_opset(proto) -> int:
    """The default-domain ("" / ai.onnx) opset version of a ModelProto."""
    return next(entry.version for entry in proto.opset_import if entry.domain in ("", "ai.onnx"))


def occupancy_metadata(model: nn.Module) -> dict | None:
    """The model's occupancy bitfield for the viewer (fast field), or None.

    {"resolution": G, "center": [3], "radius": [3] half side per axis (older files: one
    number), "bits": base64 of np.packbits of the
    [G, G, G] bool grid in C order, indexed [x cell, y cell, z cell]} — cell index
    floor((p − center)/radius + 1) · G/2, as `train.fast.FastField.occupied` computes it.
    """
    grid = getattr(model, "occupancy", None)
    if grid is None:
        return None
    import base64

    bits = np.packbits(grid.detach().cpu().numpy().astype(bool).reshape(-1))
    return {"resolution": int(grid.shape[0]),
            "center": [float(c) for c in model.config.center],
            "radius": [float(r) for r in model.config.half_extent],
            "bits": base64.b64encode(bits.tobytes()).decode("ascii")}


def export_model(
    model: nn.Module,
    kind: str,
    render_config: dict,
    metrics: dict | None,
    out_path: str | os.PathLike,
    opset: int | None = None,
    *,
    iteration: int | None = None,
    source: str = "render_config",
) -> Path:
    """Export `model` of `kind` to a self-contained ONNX file at `out_path` (written atomically).

    render_config / metrics: as stored in the checkpoint (module docstring lists what is kept).
    Returns the path written.
    """
    onnx = _require_exporter()
    out_path = Path(out_path)
    if out_path.is_dir():
        raise UserError(f"{out_path}: is a folder; give a file name, "
                        f"e.g. {out_path / 'model.onnx'}")
    metadata = build_metadata(kind, model.config.to_dict(), render_config, metrics,
                              iteration=iteration, source=source)
    occupancy = occupancy_metadata(model)
    if occupancy is not None:
        metadata["occupancy"] = occupancy
    try:
        with atomic_path(out_path) as tmp:
            proto = export_graph(model, kind, opset)
            metadata["opset"] = graph_opset(proto)
            del proto.metadata_props[:]
            for key, value in metadata.items():
                entry = proto.metadata_props.add()
                entry.key, entry.value = key, json.dumps(value)
            proto.doc_string = (f"nerf-onnx {kind} model; metadata_props hold JSON "
                                "(see export/onnx_export.py)")
            onnx.save_model(proto, tmp, save_as_external_data=False)
    except OSError as error:  # e.g. the final rename onto `out_path`
        raise UserError(f"{out_path}: cannot write ({error.strerror or error})") from None
    return out_path


def export_checkpoint(checkpoint_path: str | os.PathLike, out_path: str | os.PathLike,
                      opset: int | None = None) -> Path:
    """Load a checkpoint, rebuild its model and export it (see `export_model`)."""
    payload = load_checkpoint(checkpoint_path)
    model = build_model(payload, checkpoint_path)
    return export_model(
        model, payload["kind"], payload.get("render_config") or {}, payload.get("metrics") or {},
        out_path, opset, iteration=payload.get("iteration"), source=str(checkpoint_path),
    )


# --- parity: ORT against torch -------------------------------------------------------------


@dataclass
class ParityRow:
    """One output of one input set: how far onnxruntime is from torch."""

    inputs: str  # which input set ("random", "pose 0 rays", ...)
    n: int  # rows fed
    output: str  # "rgb" or "sigma"
    max_abs_diff: float
    ok: bool  # |ort − torch| <= atol + rtol·|torch| everywhere
    torch_repeat_diff: float  # max |torch − torch| between two identical reference calls


def torch_outputs(model: nn.Module, kind: str, inputs: dict[str, np.ndarray],
                  chunk: int = runtime.DEFAULT_CHUNK) -> dict[str, np.ndarray]:
    """The torch reference for the exported graph, chunked like the runtime.

    inputs: {"points", "directions"} [n, 3] or {"coords"} [n, 2]. Returns {"rgb": [n, 3],
    "sigma": [n]} (scene) or {"rgb": [n, 3]} (image), float32 numpy.
    """
    module = graph_module(model, kind)
    names = runtime.IMAGE_INPUTS if kind == runtime.IMAGE_KIND else runtime.SCENE_INPUTS
    tensors = [torch.from_numpy(np.ascontiguousarray(inputs[name], np.float32)) for name in names]
    pieces: list[tuple] = []
    with torch.inference_mode():
        for start in range(0, len(tensors[0]), chunk):
            out = module(*(t[start:start + chunk] for t in tensors))
            pieces.append(out if isinstance(out, tuple) else (out,))
    outputs = [torch.cat(parts).numpy() for parts in zip(*pieces)]
    if kind == runtime.IMAGE_KIND:
        return {"rgb": outputs[0]}
    return {"rgb": outputs[0], "sigma": outputs[1].reshape(-1)}


def onnx_outputs(onnx_model: runtime.OnnxModel, inputs: dict[str, np.ndarray],
                 chunk: int = runtime.DEFAULT_CHUNK) -> dict[str, np.ndarray]:
    """Same as `torch_outputs`, through an opened ONNX model."""
    if onnx_model.is_image:
        return {"rgb": onnx_model.run_coords_chunked(inputs["coords"], chunk)}
    rgb, sigma = onnx_model.run(inputs["points"], inputs["directions"], chunk)
    return {"rgb": rgb, "sigma": sigma}


def parity_inputs(metadata: dict, n_random: int = 10_000, max_rays: int = 1024,
                  seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Named input sets for a parity check, from a model's metadata.

    Scene kinds: "random" (points uniform in the cube scene_center ± scene_radius, raw normal
    directions) and "pose 0 rays" (rays of the first training camera — at most `max_rays`,
    evenly spaced over the pixels — sampled at the stratified depths between near and far).
    Image: "random" coords in [0, 1]² and the "pixel grid" of image_size.
    """
    rng = np.random.default_rng(seed)
    if metadata["kind"] == runtime.IMAGE_KIND:
        H, W = metadata["image_size"]
        ys, xs = np.meshgrid(np.linspace(0, 1, H), np.linspace(0, 1, W), indexing="ij")
        grid = np.stack((xs, ys), axis=-1).reshape(-1, 2)
        return {"random": {"coords": rng.random((n_random, 2))},
                "pixel grid": {"coords": grid}}
    from train.rays import get_rays
    from train.sampling import stratified_sampling

    center = np.asarray(metadata["scene_center"])
    radius = float(metadata["scene_radius"]) or 1.0
    random_set = {
        "points": center + radius * rng.uniform(-1, 1, (n_random, 3)),
        "directions": rng.normal(size=(n_random, 3)),
    }
    pose = torch.tensor(metadata["poses"][0], dtype=torch.float32)
    K = torch.tensor(metadata["intrinsics"], dtype=torch.float32)
    origins, directions = get_rays(metadata["height"], metadata["width"], K, pose)
    origins, directions = origins.reshape(-1, 3), directions.reshape(-1, 3)
    keep = torch.linspace(0, len(origins) - 1, min(max_rays, len(origins))).round().long()
    origins, directions = origins[keep], directions[keep]
    points, _ = stratified_sampling(origins, directions, metadata["near"], metadata["far"],
                                    metadata["n_samples"])
    per_sample = directions.unsqueeze(-2).expand(points.shape)
    rays_set = {"points": points.reshape(-1, 3).numpy(),
                "directions": per_sample.reshape(-1, 3).numpy()}
    return {"random": random_set, f"pose 0 rays ({len(keep)} × {metadata['n_samples']})": rays_set}


def check_parity(model: nn.Module, onnx_model: runtime.OnnxModel,
                 chunk: int = runtime.DEFAULT_CHUNK, atol: float = PARITY_ATOL,
                 rtol: float = PARITY_RTOL) -> list[ParityRow]:
    """Run an opened export (`runtime.open_model`) with onnxruntime and `model` with torch on
    `parity_inputs(onnx_model.metadata)`; one ParityRow per input set and output."""
    kind = onnx_model.kind
    rows = []
    for label, inputs in parity_inputs(onnx_model.metadata).items():
        inputs = {name: np.asarray(value, np.float32) for name, value in inputs.items()}
        # The reference is computed twice and the second call is used. Seen here (torch 2.13
        # CPU/MKL, 2 threads, under load): in a few fresh processes the first large torch.sin
        # after an export was off by up to 1.5e-4 at the encoding's ~2000 rad arguments, for
        # one thread's share of the rows, while a repeat was exact (ORT never varied). The
        # repeat difference is reported so an unstable reference is not blamed on the export.
        first = torch_outputs(model, kind, inputs, chunk)
        reference = torch_outputs(model, kind, inputs, chunk)
        result = onnx_outputs(onnx_model, inputs, chunk)
        for name, expected in reference.items():
            error = np.abs(result[name].astype(np.float64) - expected)
            ok = bool(np.all(error <= atol + rtol * np.abs(expected)))  # NaN -> not ok
            repeat = float(np.abs(first[name] - expected).max(initial=0.0))
            n = len(next(iter(inputs.values())))
            rows.append(ParityRow(label, n, name, float(error.max(initial=0.0)), ok, repeat))
    return rows


def check_model_file(onnx_path: str | os.PathLike) -> None:
    """onnx.checker with full_check (strict shape inference too); raises
    onnx.checker.ValidationError (or InferenceError) if the file is not a valid model."""
    onnx = _require_exporter()
    onnx.checker.check_model(str(onnx_path), full_check=True)

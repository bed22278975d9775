"""The proof that an export agrees with its checkpoint: onnxruntime against torch (torch side).

`nerf-export --check` and the tests call `check_parity`; the viewer's own parity tests
(tests/viewer) tie the numpy rays and the GLSL compositor to the same torch reference.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from export.format import runtime
from export.format.metadata import IMAGE_INPUTS, IMAGE_KIND, SCENE_INPUTS
from export.format.scene_model import SceneModel
from export.onnx_export import graph_module, require_exporter
from train.rays import get_rays
from train.scene_model import sample_along_rays, warp_rays

PARITY_ATOL = 1e-5
PARITY_RTOL = 1e-5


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
    names = IMAGE_INPUTS if kind == IMAGE_KIND else SCENE_INPUTS
    tensors = [torch.from_numpy(np.ascontiguousarray(inputs[name], np.float32)) for name in names]
    pieces: list[tuple] = []
    with torch.inference_mode():
        for start in range(0, len(tensors[0]), chunk):
            out = module(*(t[start:start + chunk] for t in tensors))
            pieces.append(out if isinstance(out, tuple) else (out,))
    outputs = [torch.cat(parts).numpy() for parts in zip(*pieces)]
    if kind == IMAGE_KIND:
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
    if metadata["kind"] == IMAGE_KIND:
        H, W = metadata["image_size"]
        ys, xs = np.meshgrid(np.linspace(0, 1, H), np.linspace(0, 1, W), indexing="ij")
        grid = np.stack((xs, ys), axis=-1).reshape(-1, 2)
        return {"random": {"coords": rng.random((n_random, 2))},
                "pixel grid": {"coords": grid}}

    scene_model = SceneModel.from_dict(metadata.get("scene_model"))
    # the network's points: the world around the scene, or a warped scene's space (NDC: ±1)
    # (unbounded: the contracted cube ±2)
    center = np.zeros(3) if scene_model.warped else np.asarray(metadata["scene_center"])
    radius = (2.0 if scene_model.contracted else 1.0) if scene_model.warped else \
        float(metadata["scene_radius"]) or 1.0
    random_set = {
        "points": center + radius * rng.uniform(-1, 1, (n_random, 3)),
        "directions": rng.normal(size=(n_random, 3)),
    }
    pose = torch.tensor(metadata["poses"][0], dtype=torch.float32)
    K = torch.tensor(metadata["intrinsics"], dtype=torch.float32)
    origins, directions = get_rays(metadata["height"], metadata["width"], K, pose)
    origins, directions = origins.reshape(-1, 3), directions.reshape(-1, 3)
    keep = torch.linspace(0, len(origins) - 1, min(max_rays, len(origins))).round().long()
    origins, directions, seen = warp_rays(scene_model, origins[keep], directions[keep])
    points, _, _ = sample_along_rays(scene_model, origins, directions, metadata["near"],
                                     metadata["far"], metadata["n_samples"])
    per_sample = seen.unsqueeze(-2).expand(points.shape)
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
    onnx = require_exporter()
    onnx.checker.check_model(str(onnx_path), full_check=True)

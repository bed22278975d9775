"""checkpoint.pt -> model.onnx: the graph the viewer runs and its metadata (torch side).

The contract itself (graph names, metadata keys, validation) is `export/format/metadata.py`;
this module traces the model with the dynamo exporter (weights embedded, no external data file;
`n` a dynamic dimension, any n >= 1) and writes that metadata beside the graph.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import warnings
from pathlib import Path

import torch
from torch import nn

from export.format.errors import UserError, atomic_path
from export.format.metadata import (IMAGE_INPUTS, IMAGE_KIND, IMAGE_OUTPUTS, SCENE_INPUTS,
                                    SCENE_OUTPUTS, build_metadata, encode)
from export.format.occupancy import pack_occupancy
from train.checkpoint import MODEL_KINDS, build_model, load_checkpoint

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
    needed = "forward_coords" if kind == IMAGE_KIND else "forward_raw"
    if not hasattr(model, needed):
        raise UserError(f"{type(model).__name__} has no {needed}(): cannot export kind {kind!r}")
    model = copy.deepcopy(model).to(device="cpu", dtype=torch.float32).eval()
    if getattr(model, "lookup", None) == "atlas":  # the fast field: its grids as atlas tiles
        model.store_tiles_for_export()
    return ImageGraph(model) if kind == IMAGE_KIND else SceneGraph(model)


def require_exporter():
    try:  # here, so that a missing exporter is a one-line error that says what to install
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
    onnx = require_exporter()
    module = graph_module(model, kind)
    if kind == IMAGE_KIND:
        names, outputs, widths = IMAGE_INPUTS, IMAGE_OUTPUTS, (2,)
    else:
        names, outputs, widths = SCENE_INPUTS, SCENE_OUTPUTS, (3, 3)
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
    """The model's occupancy bitfield for the viewer (`export.format.occupancy`), or None."""
    grid = getattr(model, "occupancy", None)
    if grid is None:
        return None
    return pack_occupancy(grid.detach().cpu().numpy(), model.config.center,
                          model.config.half_extent)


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
    onnx = require_exporter()
    out_path = Path(out_path)
    if out_path.is_dir():
        raise UserError(f"{out_path}: is a folder; give a file name, "
                        f"e.g. {out_path / 'model.onnx'}")
    metadata = build_metadata(kind, model.config.to_dict(), render_config, metrics,
                              iteration=iteration,
                              occupancy=occupancy_metadata(model), source=source)
    try:
        with atomic_path(out_path) as tmp:
            proto = export_graph(model, kind, opset)
            metadata["opset"] = graph_opset(proto)
            del proto.metadata_props[:]
            for key, value in encode(metadata).items():
                entry = proto.metadata_props.add()
                entry.key, entry.value = key, value
            proto.doc_string = (f"nerf-onnx {kind} model; metadata_props hold JSON "
                                "(see export/format/metadata.py)")
            onnx.save_model(proto, tmp, save_as_external_data=False)
    except OSError as error:
        raise UserError(f"{out_path}: cannot write ({error.strerror or error})") from None
    return out_path


def export_checkpoint(checkpoint_path: str | os.PathLike, out_path: str | os.PathLike,
                      opset: int | None = None, lookup: str | None = None) -> Path:
    """Load a checkpoint, rebuild its model and export it (see `export_model`); lookup: the
    fast field's grid lookup in the graph (`set_lookup`)."""
    payload = load_checkpoint(checkpoint_path)
    model = set_lookup(build_model(payload, checkpoint_path), lookup, str(checkpoint_path))
    return export_model(
        model, payload["kind"], payload.get("render_config") or {}, payload.get("metrics") or {},
        out_path, opset, iteration=payload.get("iteration"), source=str(checkpoint_path),
    )


LOOKUPS = ("atlas", "3d")


def set_lookup(model: nn.Module, lookup: str | None, source: str) -> nn.Module:
    """`model` with its grids looked up by `lookup` (`train.fast.FastField.lookup`: "atlas"
    or "3d") in the graph and in torch's reference; None keeps the model's own. UserError
    for a model without grids."""
    if lookup is None:
        return model
    if lookup not in LOOKUPS:
        raise UserError(f"--lookup must be one of {', '.join(LOOKUPS)}, got {lookup!r}")
    if not hasattr(model, "lookup"):
        raise UserError(f"--lookup {lookup}: {source} is a {type(model).__name__}, which has no "
                        f"grids to look up (only the fast field has)")
    model.lookup = lookup
    return model

"""checkpoint.pt: everything needed to rebuild a trained model without any other file.

Layout (see DESIGN.md):
    {"format": 2, "kind": "image" | "nerf" | "fast", "model_config": {...}, "render_config": {...},
     "state_dict": ..., "optimizer": ... | None, "iteration": n, "metrics": {...},
     "producer": "nerf-onnx <version>"}

render_config for scene kinds: near, far, n_samples, height, width, intrinsics [3][3],
poses [N][4][4] (training cameras, camera-to-world OpenCV), background [3], scene_center [3],
scene_radius, plus the preset name. For image kinds: image_size [H, W].

Format 2 stores the fast field's grids depth fastest (`train.grid_gradient.stored_grid`), with
their Adam moments; a format 1 checkpoint's grids are transposed so when it is read.
"""

from __future__ import annotations

import itertools
import os
import shutil
import threading
from dataclasses import fields
from pathlib import Path

import torch

from export.format.errors import UserError, atomic_path
from export.format.metadata import build_metadata, producer
from train.fast import FastConfig, FastField
from train.grid_gradient import stored_grid
from train.models import ImageMLP, ImageMLPConfig, NerfConfig, NerfMLP

CHECKPOINT_FORMAT = 2

# kind -> (config dataclass, module class). New scene models register here.
MODEL_KINDS: dict[str, tuple[type, type]] = {
    "image": (ImageMLPConfig, ImageMLP),
    "nerf": (NerfConfig, NerfMLP),
    "fast": (FastConfig, FastField),
}


def save_checkpoint(
    path: str | os.PathLike,
    *,
    kind: str,
    model: torch.nn.Module,
    render_config: dict,
    iteration: int,
    metrics: dict | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    extra: dict | None = None,
) -> None:
    """Write atomically: a crash mid-save never leaves a truncated checkpoint behind. The
    checkpoint it replaces is deleted by a thread (`_set_aside`), not by the caller."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}")
    payload = {
        "format": CHECKPOINT_FORMAT,
        "kind": kind,
        "model_config": model.config.to_dict(),
        "render_config": render_config,
        "state_dict": model.state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "iteration": int(iteration),
        "metrics": metrics or {},
        "producer": producer(),
        **(extra or {}),
    }
    old = None
    try:
        with atomic_path(path) as tmp:
            try:
                torch.save(payload, tmp)
            except RuntimeError as error:  # torch's zip writer: "[enforce fail at ...]" on ENOSPC
                free = shutil.disk_usage(Path(tmp).parent).free
                raise UserError(f"{path}: cannot write the checkpoint (disk full? {free} bytes "
                                f"free: {str(error).splitlines()[0][:80]})") from None
            old = _set_aside(Path(path))
    except BaseException:
        if old is not None:  # the rename failed: the old checkpoint is still `path`
            old.unlink(missing_ok=True)
        raise
    if old is not None:
        removal = threading.Thread(target=old.unlink, kwargs={"missing_ok": True},
                                   name="remove the replaced checkpoint")
        removal.start()
        _REMOVALS.append(removal)


_ASIDE = itertools.count()
_REMOVALS: list[threading.Thread] = []


def finish_removals() -> None:
    """Wait until the checkpoints that saves replaced are gone (`save_checkpoint`): a run
    ends with only its own files in its folder."""
    while _REMOVALS:
        _REMOVALS.pop().join()


def _set_aside(path: Path) -> Path | None:
    """A second name (hard link) for the checkpoint at `path` that is about to be replaced, or
    None (no file there, or no hard links on this file system). With it the rename does not
    free the old file's blocks itself: fern's 690 MB took 0.2–0.4 s of each save, now a
    thread's (BENCHMARKS.md, "Session 31"). The name is one a run's start sweeps up
    (`.checkpoint.*.pt`) if a kill leaves it behind; a thread that is not a daemon finishes
    before the process exits."""
    if not path.is_file():
        return None
    aside = path.with_name(f".{path.stem}.replaced-{os.getpid()}-{next(_ASIDE)}{path.suffix}")
    try:
        os.link(path, aside)
    except OSError:
        return None
    return aside


def all_finite(tensor: torch.Tensor) -> bool:
    """Whether every entry of `tensor` is finite. One sum first (NaN and ±inf carry through
    it): fern's 57 M grid entries in ~10 ms against 0.1 s for `isfinite(...).all()`, which runs
    only when the sum is not finite (finite values whose sum overflows)."""
    return bool(torch.isfinite(tensor.sum())) or bool(torch.isfinite(tensor).all())


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read and validate a checkpoint; UserError (naming the file) if it is not one of ours."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for corrupt files
        reason = str(error).splitlines()[0][:120] if str(error) else type(error).__name__
        raise UserError(f"{path}: not a readable checkpoint ({reason})") from None
    if not isinstance(payload, dict) or "kind" not in payload or "state_dict" not in payload:
        raise UserError(f"{path}: not a nerf-onnx checkpoint (no 'kind'/'state_dict')")
    if payload["kind"] not in MODEL_KINDS:
        known = ", ".join(sorted(MODEL_KINDS))
        raise UserError(f"{path}: unknown model kind {payload['kind']!r} (known: {known})")
    version = payload.get("format", 1)
    if isinstance(version, bool) or not isinstance(version, int) or version > CHECKPOINT_FORMAT:
        raise UserError(f"{path}: checkpoint format {version!r} is not supported by this "
                        f"nerf-onnx (it reads formats 1 to {CHECKPOINT_FORMAT}; a newer "
                        f"version wrote the file?)")
    if not isinstance(payload.get("render_config", {}), dict):
        raise UserError(f"{path}: 'render_config' must be a dict")
    return _upgraded(payload) if version < 2 else payload


def _upgraded(payload: dict) -> dict:
    """A format 1 checkpoint as format 2: a fast field's grids ("grids.N" of the state dict,
    [1, C, D, H, W]) and their Adam moments stored depth fastest (`stored_grid`). A fast
    field's only 5-D tensors are its grids, so every 5-D tensor of its optimiser's state is
    a grid's moment."""
    if payload["kind"] != "fast":
        return {**payload, "format": 2}
    state_dict = {name: stored_grid(t) if name.startswith("grids.") and t.dim() == 5 else t
                  for name, t in payload["state_dict"].items()}
    optimizer = payload.get("optimizer")
    if optimizer:
        optimizer = {**optimizer, "state": {
            index: {key: stored_grid(t) if torch.is_tensor(t) and t.dim() == 5 else t
                    for key, t in state.items()}
            for index, state in optimizer["state"].items()}}
    return {**payload, "format": 2, "state_dict": state_dict, "optimizer": optimizer}


def scene_render_config(payload: dict, path: str | os.PathLike) -> dict:
    """A scene checkpoint's render_config (near, far, n_samples, height, width, intrinsics,
    poses, ...), checked as the exporter checks it (`metadata.build_metadata`), so the torch
    renderers fail on a missing or malformed key with the one line the viewer would print."""
    render_config = payload.get("render_config") or {}
    metadata = build_metadata(payload["kind"], payload.get("model_config") or {}, render_config,
                              source=str(path))
    return {**render_config, "n_samples": metadata["n_samples"],
            "scene_model": metadata["scene_model"]}


def build_model(payload: dict, path: str | os.PathLike = "checkpoint") -> torch.nn.Module:
    """Rebuild the module from a loaded checkpoint's config and load its weights (eval mode)."""
    config_cls, model_cls = MODEL_KINDS[payload["kind"]]
    names = {f.name for f in fields(config_cls)}
    raw = payload.get("model_config") or {}
    unknown = set(raw) - names
    if unknown:
        raise UserError(f"{path}: model_config has unknown fields {sorted(unknown)}")
    model = model_cls(config_cls(**raw))
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as error:
        raise UserError(f"{path}: weights do not match the model config ({str(error)[:100]})") from None
    for name, tensor in model.state_dict().items():
        if tensor.is_floating_point() and not all_finite(tensor):
            raise UserError(f"{path}: weight {name} holds NaN or infinite values (a diverged "
                            f"run); retrain, e.g. with a smaller --lr")
    return model.eval()

"""`nerf-train render`: the torch reference renders that the viewer is compared with."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from export.files import UserError, atomic_path
from train.checkpoint import build_model, load_checkpoint
from train.fit_scene import render_view
from train.metrics import psnr


def load_poses_file(path: str | Path) -> dict:
    """Read a course-format .npz for rendering: `poses` [N, 4, 4] required; `images`
    [N, H, W, 3] and `intrinsics` [3, 3] optional. UserError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such poses file")
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise UserError(f"{path}: not a readable .npz ({error})") from None
    poses = arrays.get("poses")
    if poses is None:
        raise UserError(f"{path}: no 'poses' array (keys: {sorted(arrays)})")
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)) or len(poses) == 0:
        raise UserError(f"{path}: 'poses' must be [N, 4, 4], got {list(poses.shape)}")
    if not np.isfinite(poses).all():
        raise UserError(f"{path}: 'poses' contains NaN or infinity")
    out = {"poses": poses.astype(np.float32)}
    images = arrays.get("images")
    if images is not None:
        if images.ndim != 4 or images.shape[0] != len(poses) or images.shape[-1] not in (3, 4):
            raise UserError(f"{path}: 'images' must be [N, H, W, 3] matching poses, "
                            f"got {list(images.shape)}")
        images = images.astype(np.float32) / (255.0 if images.dtype == np.uint8 else 1.0)
        out["images"] = images[..., :3]
    if "intrinsics" in arrays:
        K = arrays["intrinsics"].astype(np.float32)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise UserError(f"{path}: 'intrinsics' must be a finite [3, 3] matrix")
        out["intrinsics"] = K
    return out


def render_poses_file(checkpoint, poses_path, out_path, chunk=2**15, device="cpu",
                      progress=True) -> dict:
    """Render every pose with the checkpoint; write images/depth/opacity float32 to out_path.

    Size and K come from the poses file when it has them (images, intrinsics), else from the
    checkpoint's render config. Returns {"images", "depth", "opacity", "psnr" (or None)}.
    """
    out_path = Path(out_path)
    if out_path.suffix != ".npz":
        raise UserError(f"{out_path}: output must end in .npz")
    payload = load_checkpoint(checkpoint)
    if payload["kind"] == "image":
        raise UserError(f"{checkpoint}: an image model has no poses to render; "
                        f"use nerf-view for image models")
    render_config = payload["render_config"]
    model = build_model(payload, checkpoint).to(device)
    data = load_poses_file(poses_path)
    K = data.get("intrinsics", np.asarray(render_config["intrinsics"], dtype=np.float32))
    if "images" in data:
        H, W = data["images"].shape[1:3]
    else:
        H, W = int(render_config["height"]), int(render_config["width"])
    images, depth, opacity, scores = [], [], [], []
    for i, pose in enumerate(tqdm(data["poses"], desc="render", unit="view",
                                  disable=not progress)):
        r = render_view(model, pose, K, H, W, render_config["near"], render_config["far"],
                        render_config["n_samples"], chunk, device)
        images.append(r.rgb.cpu().numpy())
        depth.append(r.depth.cpu().numpy())
        opacity.append(r.opacity.cpu().numpy())
        if "images" in data:
            score = psnr(np.mean((images[-1] - data["images"][i]) ** 2))
            scores.append(score)
            print(f"view {i}: PSNR {score:.2f} dB")
    result = {"images": np.stack(images).astype(np.float32),
              "depth": np.stack(depth).astype(np.float32),
              "opacity": np.stack(opacity).astype(np.float32)}
    with atomic_path(out_path) as tmp:
        np.savez(tmp, **result, poses=data["poses"], intrinsics=K)
    if scores:
        print(f"mean PSNR {np.mean(scores):.2f} dB over {len(scores)} views -> {out_path}")
    else:
        print(f"rendered {len(images)} views -> {out_path}")
    result["psnr"] = scores or None
    return result

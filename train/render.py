"""`nerf-train render`: the torch reference renders that the viewer is compared with."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from export.files import UserError, atomic_path
from export.posefile import read_poses_file, to_file_intrinsics
from train.checkpoint import build_model, load_checkpoint
from train.fit_scene import render_view
from train.metrics import psnr


load_poses_file = read_poses_file  # the one reader, shared with the viewer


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
        np.savez(tmp, **result, poses=data["poses"],
                 intrinsics=to_file_intrinsics(K).astype(np.float32))  # as read_poses_file reads
    if scores:
        print(f"mean PSNR {np.mean(scores):.2f} dB over {len(scores)} views -> {out_path}")
    else:
        print(f"rendered {len(images)} views -> {out_path}")
    result["psnr"] = scores or None
    return result

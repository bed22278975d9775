"""A checked structure-from-motion result -> the dataset folder `nerf-train scene` reads.

Torch-free. The folder `nerf-train poses --out DATA_DIR` leaves (built in a temporary folder
beside DATA_DIR and renamed at the end, so a failed run leaves nothing):

    images/           the images the cameras fit: undistorted (pycolmap.undistort_images) when
                      the camera model has distortion, else the prepared photos or frames; a
                      photo keeps its own file name
    sparse/0/         the COLMAP model of images/ (PINHOLE after undistortion): what
                      `train.colmap` reads, with the sparse points that bound the scene
    transforms.json   nerfstudio-style: OpenGL camera-to-world `transform_matrix` per frame in
                      COLMAP's world frame (nothing re-oriented or scaled: `applied_transform` is
                      the identity, written so that tools which apply it agree), intrinsics in
                      the image-plane convention, `file_path` images/<name>, `colmap_image_id`
    points3D.ply      the sparse points with their colours (`ply_file_path` in transforms.json)
    colmap/           the model as mapped (its distortion), database.db (features, matches)
    poses.json        the summary: registered / dropped images and why, per-camera checks,
                      reprojection error, seconds per stage

`train.data.load_scene(DATA_DIR)` reads sparse/0 (the COLMAP loader: bounds from the points);
`load_scene(DATA_DIR/transforms.json)` reads the same cameras.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from export.format.conventions import GL_TO_CV
from train.sfm import SfmResult, pycolmap, quiet_colmap

DISTORTION_FREE = ("PINHOLE", "SIMPLE_PINHOLE")


def write_dataset(result: SfmResult, image_dir: Path, out: Path, source: Path,
                  options: dict) -> dict:
    """Write the layout of the module docstring into `out` (an empty folder); returns the
    summary written to poses.json."""
    start = time.perf_counter()
    reconstruction = result.reconstruction
    mapped = out / "colmap" / "sparse" / "0"
    mapped.mkdir(parents=True)
    reconstruction.write(str(mapped))
    if result.database is not None:
        shutil.copyfile(result.database, out / "colmap" / "database.db")
    names = sorted(image.name for image in reconstruction.images.values() if image.has_pose)
    distorted = any(camera.model_name not in DISTORTION_FREE
                    for camera in reconstruction.cameras.values())
    if distorted:
        scratch = out / ".undistorted"
        with quiet_colmap():
            pycolmap.undistort_images(str(scratch), str(mapped), str(image_dir),
                                      image_names=names)
        (out / "sparse").mkdir()
        shutil.move(str(scratch / "sparse"), str(out / "sparse" / "0"))
        shutil.move(str(scratch / "images"), str(out / "images"))
        shutil.rmtree(scratch)
        model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    else:
        (out / "images").mkdir()
        for name in names:
            (out / "images" / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(image_dir / name, out / "images" / name)
        shutil.copytree(mapped, out / "sparse" / "0")
        model = reconstruction
    model.export_PLY(str(out / "points3D.ply"))
    (out / "transforms.json").write_text(json.dumps(transforms(model), indent=2) + "\n")
    result.seconds["write"] = time.perf_counter() - start
    summary = summarise(result, source, options, undistorted=distorted)
    (out / "poses.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def camera_to_world(image) -> np.ndarray:
    """[4, 4] camera-to-world, OpenCV axes, of a registered pycolmap image."""
    pose = np.eye(4)
    pose[:3] = image.cam_from_world().inverse().matrix()
    return pose


def transforms(model) -> dict:
    """The transforms.json document of a distortion-free model (module docstring)."""
    cameras = model.cameras
    images = sorted((image for image in model.images.values() if image.has_pose),
                    key=lambda image: image.name)
    shared = len({image.camera_id for image in images}) == 1
    frames = []
    for image in images:
        frame = {"file_path": f"images/{image.name}",
                 "transform_matrix": (camera_to_world(image) @ GL_TO_CV).tolist(),
                 "colmap_image_id": int(image.image_id)}
        if not shared:
            frame.update(_intrinsics(cameras[image.camera_id]))
        frames.append(frame)
    document = {"camera_model": "PINHOLE"}
    if shared:
        document.update(_intrinsics(cameras[images[0].camera_id]))
    document.update(frames=frames, applied_transform=np.eye(4)[:3].tolist(),
                    ply_file_path="points3D.ply")
    return document


def summarise(result: SfmResult, source: Path, options: dict, undistorted: bool) -> dict:
    model = result.reconstruction
    checks = {name: {"registered": check.registered and name not in result.dropped,
                     "reprojection_px": _number(check.reprojection_px),
                     "points": check.points,
                     "disagreement_deg": _number(check.disagreement_deg),
                     "neighbours": check.neighbours}
              for name, check in sorted(result.checks.items())}
    return {
        "source": str(source),
        "images": len(result.checks),
        "registered": len(result.registered),
        "dropped": dict(sorted(result.dropped.items())),
        "retried": result.retried,
        "mean_reprojection_px": round(float(model.compute_mean_reprojection_error()), 4),
        "points": int(model.num_points3D()),
        "undistorted": undistorted,
        "seconds": {stage: round(value, 2) for stage, value in result.seconds.items()},
        "options": options,
        "cameras": checks,
    }


def _intrinsics(camera) -> dict:
    # COLMAP's principal point is in image-plane coordinates, as transforms.json's is
    K = camera.calibration_matrix()
    return {"fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]),
            "cy": float(K[1, 2]), "w": int(camera.width), "h": int(camera.height)}


def _number(value: float):
    return None if value != value else round(float(value), 4)

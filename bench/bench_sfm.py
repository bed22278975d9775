"""Photos -> poses (issue 27): `nerf-train poses` on the fern photos, per-stage seconds, images
registered, reprojection error; the recovered cameras against LLFF's poses_bounds.npy after a
similarity alignment (Umeyama); then the fast preset trained on each and scored on the same
LLFF test views (0, 8, 16: IMG_4026, IMG_4034, IMG_4042, theirs from the same SfM run).

    python bench/bench_sfm.py                       # fern photos, 300 s trainings
    python bench/bench_sfm.py --budget 0            # SfM and the alignment only
    python bench/bench_sfm.py --budget 0 --others   # + the rendered room (forward, 360°), a video

The SfM dataset goes to bench/out/sfm_fern/<name>/ and the runs beside bench_llff's
(bench/out/llff_<data>_<downscale>_<budget>s/); --overwrite replaces them. Runs one after the
other: two heavy jobs on 2 cores spoil both. The recovered dataset's images are the photos
undistorted (SIMPLE_RADIAL), trained at --sfm-downscale 2 (~497×372), the LLFF run at images_8
(504×378): the same views at about the same size, not the same pixels.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.bench_llff import one  # noqa: E402
from bench.common import machine, run_python, show_defaults, table  # noqa: E402
from export.format.conventions import GL_TO_CV  # noqa: E402
from train.llff import read_poses_bounds  # noqa: E402
from train.sfm import align_cameras  # noqa: E402

FERN = ROOT.parent / "shared" / "data" / "fern"
OUT = ROOT / "bench" / "out"


def recovered_poses(data: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, [N, 4, 4] OpenCV camera-to-world, fx per view) from the dataset's transforms.json."""
    document = json.loads((data / "transforms.json").read_text())
    frames = sorted(document["frames"], key=lambda frame: frame["file_path"])
    names = [Path(frame["file_path"]).name for frame in frames]
    poses = np.stack([np.asarray(frame["transform_matrix"]) @ GL_TO_CV for frame in frames])
    fx = np.array([frame.get("fl_x", document.get("fl_x")) for frame in frames], float)
    return names, poses, fx


def plain_pycolmap(photos: Path, work: Path) -> dict:
    """pycolmap's defaults, one call per stage (what the issue measured while planning): the
    baseline of the command's own cost (its bars, blocks and checks), in the same session."""
    import pycolmap

    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    pycolmap.logging.minloglevel = 3
    seconds = {}
    start = time.perf_counter()
    pycolmap.extract_features(str(work / "db.db"), str(photos),
                              camera_mode=pycolmap.CameraMode.SINGLE)
    seconds["extract"] = time.perf_counter() - start
    pycolmap.match_exhaustive(str(work / "db.db"))
    seconds["match"] = time.perf_counter() - start - seconds["extract"]
    models = pycolmap.incremental_mapping(str(work / "db.db"), str(photos), str(work / "sparse"))
    seconds["map"] = time.perf_counter() - start - seconds["extract"] - seconds["match"]
    best = max(models.values(), key=lambda model: model.num_reg_images())
    return {"registered": best.num_reg_images(), "reproj": best.compute_mean_reprojection_error(),
            "seconds": seconds, "total": time.perf_counter() - start}


def other_captures(photos: Path, out: Path) -> list[list]:
    """Captures beyond the fern photos, through the whole command, against their true cameras:
    the project's rendered room, forward-facing and 360° (train.room: 24 views at 320×240), and
    the fern photos as a video (20 frames at 2 fps, H.264: the video route, sequential
    matching) against LLFF's poses."""
    import imageio_ffmpeg
    from PIL import Image

    from train.room import room_capture

    rows = []
    for kind in ("forward", "orbit"):
        folder = out / f"room_{kind}"
        names, poses, _ = room_capture(folder / "photos", views=24, width=320, height=240,
                                       kind=kind)
        rows.append(_through_poses(f"room, {kind} (rendered)", folder / "photos",
                                   folder / "data", poses, names, []))
    frames = sorted(p for p in photos.iterdir() if p.suffix.lower() in (".jpg", ".png"))
    video = out / "fern.mp4"
    first = np.asarray(Image.open(frames[0]).convert("RGB"))
    writer = imageio_ffmpeg.write_frames(str(video), first.shape[1::-1], fps=2, quality=8,
                                         macro_block_size=4)
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(np.asarray(Image.open(frame).convert("RGB"))))
    writer.close()
    known, _, _ = read_poses_bounds(FERN / "poses_bounds.npy")
    names = [f"fern_{i + 1:05d}.jpg" for i in range(len(frames))]
    rows.append(_through_poses("fern photos as a 2 fps video", video, out / "fern_video",
                               known, names, ["--fps", "2"]))
    return rows


def _through_poses(label, source, data, poses, names, extra) -> list:
    start = time.perf_counter()
    run_python(["-m", "train", "poses", str(source), "--out", str(data), "--quiet", *extra])
    wall = time.perf_counter() - start
    summary = json.loads((data / "poses.json").read_text())
    got_names, got, _ = recovered_poses(data)
    rows = [names.index(name) for name in got_names]
    errors = align_cameras(got, poses[rows])
    worst = max(summary["cameras"].values(), key=lambda c: c["disagreement_deg"] or 0)
    return [label, f"{summary['registered']} / {summary['images']}",
            ", ".join(summary["dropped"]) or "-", summary["mean_reprojection_px"],
            round(float(np.median(errors.rotation_deg)), 3),
            round(float(errors.rotation_deg.max()), 3),
            f"{100 * errors.centre_fraction.max():.2f} %", worst["disagreement_deg"],
            round(wall, 1)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--photos", type=Path, default=FERN / "photos")
    p.add_argument("--llff", type=Path, default=FERN, help="the LLFF folder of the same photos")
    p.add_argument("--name", default="fern_sfm", help="the SfM dataset's folder name")
    p.add_argument("--budget", type=float, default=300.0,
                   help="training seconds per run (0: no training)")
    p.add_argument("--sfm-downscale", type=int, default=2,
                   help="--downscale of the SfM dataset (1008 px photos / 2 ≈ images_8)")
    p.add_argument("--llff-downscale", type=int, default=8)
    p.add_argument("--poses-args", default="", help="extra `nerf-train poses` options")
    p.add_argument("--overwrite", action="store_true", help="replace earlier outputs")
    p.add_argument("--others", action="store_true",
                   help="also the rendered room (forward, 360°) and the fern photos as a video")
    p.add_argument("--baseline", action="store_true",
                   help="first time pycolmap's plain defaults on the same photos")
    args = show_defaults(p).parse_args()
    if not args.photos.is_dir():
        print(f"skipping: {args.photos} not found")
        return 0
    print(f"# {machine()}")
    data = OUT / "sfm_fern" / args.name
    if data.exists():
        if not args.overwrite:
            print(f"{data} exists (--overwrite replaces it)")
            return 2
        shutil.rmtree(data)
    data.parent.mkdir(parents=True, exist_ok=True)
    if args.baseline:
        plain = plain_pycolmap(args.photos, OUT / "sfm_fern" / "plain_pycolmap")
        print(table(["pycolmap defaults", "registered", "reproj px",
                     *[f"{s} s" for s in plain["seconds"]], "total s"],
                    [["one call per stage", plain["registered"], round(plain["reproj"], 3),
                      *[round(v, 1) for v in plain["seconds"].values()],
                      round(plain["total"], 1)]]), flush=True)
    start = time.perf_counter()
    run_python(["-m", "train", "poses", str(args.photos), "--out", str(data), "--quiet",
                *args.poses_args.split()])
    wall = time.perf_counter() - start
    summary = json.loads((data / "poses.json").read_text())
    stages = summary["seconds"]
    print(table(["images", "registered", "reproj px", "points", *[f"{s} s" for s in stages],
                 "command s"],
                [[summary["images"], summary["registered"], summary["mean_reprojection_px"],
                  summary["points"], *[round(v, 1) for v in stages.values()], round(wall, 1)]]))

    names, poses, fx = recovered_poses(data)
    known, hwf, _ = read_poses_bounds(args.llff / "poses_bounds.npy")
    photos = sorted(p.name for p in args.photos.iterdir() if p.suffix.lower() in (".jpg", ".png"))
    rows = [photos.index(name) for name in names]
    errors = align_cameras(poses, known[rows])
    width = json.loads((data / "transforms.json").read_text()).get("w")
    print(table(["cameras", "rot median °", "rot max °", "centre max (of extent)",
                 "centre median", "focal vs LLFF"],
                [[len(names), round(float(np.median(errors.rotation_deg)), 3),
                  round(float(errors.rotation_deg.max()), 3),
                  f"{100 * errors.centre_fraction.max():.2f} %",
                  f"{100 * np.median(errors.centre_fraction):.2f} %",
                  f"{np.median(fx) / width * hwf[0, 1] / hwf[0, 2]:.4f}" if width else "?"]]))
    if args.others:
        folder = OUT / "sfm_fern" / "others"
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        print(table(["capture", "registered", "dropped", "reproj px", "rot median °",
                     "rot max °", "centre max", "worst neighbour disagreement °", "command s"],
                    other_captures(args.photos, folder)), flush=True)
    if args.budget <= 0:
        return 0
    results = []
    for label, folder, downscale in (("LLFF poses", args.llff, args.llff_downscale),
                                     ("recovered poses", data, args.sfm_downscale)):
        row, _ = one(folder, downscale, args.budget, args.overwrite, args.budget, [], "")
        results.append([label, *row])
        print(table(["poses", "scene", "images", "budget", "options", "iterations", "wall s",
                     "vs budget", "test views", "test PSNR", "test SSIM"], results), flush=True)
    print(f"recovered − LLFF: {results[1][-2] - results[0][-2]:+.2f} dB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

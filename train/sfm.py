"""Camera poses from a folder of images by structure-from-motion: COLMAP's pipeline (pycolmap), checked.

Torch-free. The stages, each behind a progress bar (`recover_poses`):

    extract   SIFT features (pycolmap.extract_features) on the images downscaled to `max_size`
              for detection; keypoints are stored at full resolution, so the model fits the
              full-size images. One shared camera of `camera_model` by default; its focal-length
              prior comes from the EXIF COLMAP reads (else 1.2 × the longer side, COLMAP's guess).
    match     pairs from `pair_list`: exhaustive (every pair) up to EXHAUSTIVE_MAX images, else
              sequential (each image with its SEQUENTIAL_OVERLAP successors, frames of a video);
              matched in blocks through pycolmap.match_image_pairs, geometric verification with
              the relative pose of each pair kept (the neighbours' check below uses it).
    map       incremental mapping (pycolmap.incremental_mapping), one model (the largest).
    check     every registered camera (`check_cameras`): its mean reprojection error, the 3D
              points it sees, and its agreement with its neighbours: for its NEIGHBOURS pairs
              with the most verified matches, the angle between the relative rotation of the two
              registered cameras and the one their two-view geometry alone gives. A camera
              registered wrongly (a flipped or slid pose on repeated texture) disagrees with its
              neighbours by far more than the few tenths of a degree of a good one.
    retry     outliers are de-registered; they and the images never registered go through a
              second mapping pass that starts from the checked model, with the registration
              thresholds relaxed (RETRY_OPTIONS) and, where the first pass matched sequentially,
              exhaustive matching of the left-out images against all; then checked again.
              What still fails is dropped from the model and named, never kept silently.

Results are COLMAP's `Reconstruction`, read with `train.colmap`'s conventions once written.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from export.format.errors import UserError
from export.format.progress import progress_bar
from train.sfm_options import (BAR_STEPS, EXHAUSTIVE_MAX, MIN_IMAGES_PER_CALL, MIN_PAIRS_PER_CALL,
                               SEQUENTIAL_OVERLAP, SfmOptions)

QUIET_LOG_LEVEL = 3
"""COLMAP's glog level while the stages run: fatal only (its INFO lines would bury the bars,
its ERROR lines repeat what the UserError then says in one line)."""
NEIGHBOURS = 5
MIN_PAIR_INLIERS = 30
"""A pair counts as a neighbour for the agreement check with at least this many verified matches."""
MAX_DISAGREEMENT_DEG = 5.0
"""A camera whose median rotation disagreement with its neighbours exceeds this is an outlier."""
MAX_REPROJECTION_PX = 4.0
"""… or whose mean reprojection error exceeds this (COLMAP's own filter is 4 px per point) …"""
RELATIVE_POSE_MAX_ERROR = 4.0
"""RANSAC threshold (px) of the re-estimated two-view poses (COLMAP's verification's)."""
RELATIVE_POSE_MIN_TRIALS = 100
"""… and its least RANSAC trials (pycolmap's 1000 cost 4 s for 8 images; verified matches are
inliers already)."""
MIN_POINTS = 30
"""… or that sees fewer 3D points than this (COLMAP's abs_pose_min_num_inliers)."""
RETRY_OPTIONS = {"abs_pose_min_num_inliers": 15, "abs_pose_min_inlier_ratio": 0.15,
                 "max_reg_trials": 6}
"""The registration thresholds of the second pass (COLMAP's defaults: 30, 0.25, 3)."""


@dataclass
class CameraCheck:
    """One image's verdict after mapping."""

    name: str
    registered: bool
    reprojection_px: float = math.nan
    """Mean reprojection error of the points it sees."""
    points: int = 0
    """3D points it observes."""
    disagreement_deg: float = math.nan
    """Median angle between its registered and two-view relative rotations over its neighbours."""
    neighbours: int = 0

    @property
    def problem(self) -> str | None:
        """Why the camera cannot be trusted, or None when it passes."""
        if not self.registered:
            return "not registered"
        if self.points < MIN_POINTS:
            return f"sees {self.points} points (< {MIN_POINTS})"
        if self.disagreement_deg > MAX_DISAGREEMENT_DEG:
            return (f"disagrees with its {self.neighbours} neighbours by "
                    f"{self.disagreement_deg:.1f}° (> {MAX_DISAGREEMENT_DEG:g}°)")
        if self.reprojection_px > MAX_REPROJECTION_PX:
            return f"reprojection error {self.reprojection_px:.2f} px (> {MAX_REPROJECTION_PX:g})"
        return None


@dataclass
class SfmResult:
    reconstruction: object
    """pycolmap.Reconstruction holding only the cameras that passed."""
    checks: dict[str, CameraCheck]
    """Every input image's last check, by name."""
    dropped: dict[str, str] = field(default_factory=dict)
    """Images left out of the model and why."""
    retried: list[str] = field(default_factory=list)
    """Images the second pass was asked to (re-)register."""
    seconds: dict[str, float] = field(default_factory=dict)
    """Wall seconds per stage."""
    database: Path | None = None
    focal_priors: list[tuple[float, bool]] = field(default_factory=list)
    """Per camera, the focal length (px) mapping started from and whether it came from EXIF
    (else COLMAP's guess, 1.2 × the longer side)."""

    @property
    def registered(self) -> list[str]:
        return sorted(name for name, check in self.checks.items()
                      if check.registered and name not in self.dropped)


def pair_list(names: list[str], matcher: str, sequential: bool = False) -> list[tuple[str, str]]:
    """The image pairs to match: every pair (exhaustive), or each image with its
    SEQUENTIAL_OVERLAP successors (sequential); `auto`: exhaustive for photos up to
    EXHAUSTIVE_MAX, sequential for video frames or more photos."""
    if matcher == "auto":
        matcher = "sequential" if sequential or len(names) > EXHAUSTIVE_MAX else "exhaustive"
    if matcher == "exhaustive":
        return list(itertools.combinations(names, 2))
    return [(names[i], names[j]) for i in range(len(names))
            for j in range(i + 1, min(i + 1 + SEQUENTIAL_OVERLAP, len(names)))]


def recover_poses(image_dir: Path, names: list[str], work: Path, options: SfmOptions,
                  log=print, source: Path | None = None) -> SfmResult:
    """Run the stages of the module docstring on `names` in `image_dir`; scratch in `work`
    (the database and the models; kept for the caller to copy). source: what the messages
    name (the user's folder or video; default image_dir).

    Raises UserError when no model can be built (too few matches)."""
    with quiet_colmap(QUIET_LOG_LEVEL):
        return _recover_poses(image_dir, names, work, options, log, source or image_dir)


def _recover_poses(image_dir, names, work, options, log, source) -> SfmResult:
    pycolmap.set_random_seed(options.seed)
    work.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    seconds = {}
    with _stage(seconds, "extract"):
        priors = _extract(database, image_dir, names, options)
    with _stage(seconds, "match"):
        pairs = pair_list(names, options.matcher, options.sequential)
        _match(database, pairs, work, options, "match")
    with _stage(seconds, "map"):
        reconstruction = _map(database, image_dir, work / "sparse", names, options)
    if reconstruction is None:
        raise UserError(f"{source}: no two images matched well enough to start a model "
                        "(the photos need more overlap; try --matcher exhaustive or a larger "
                        "--max-size)")
    with _stage(seconds, "check"):
        checks = check_cameras(reconstruction, database, names, options.seed)
    retry = [name for name in names if checks[name].problem]
    result = SfmResult(reconstruction, checks, seconds=seconds, database=database,
                       focal_priors=priors)
    if retry:
        log(f"poses: retrying {len(retry)} image(s): " + "; ".join(
            f"{name} ({checks[name].problem})" for name in retry[:6])
            + (" …" if len(retry) > 6 else ""))
        with _stage(seconds, "retry"):
            result.retried = retry
            reconstruction = _retry(database, image_dir, work, reconstruction, names, retry,
                                    pairs, options)
            checks = check_cameras(reconstruction, database, names, options.seed)
        result.reconstruction, result.checks = reconstruction, checks
    for name in names:
        problem = checks[name].problem
        if problem:
            result.dropped[name] = problem
            image = reconstruction.find_image_with_name(name)
            if image is not None and image.has_pose:
                reconstruction.deregister_frame(image.frame_id)
    if reconstruction.num_reg_images() < 2:
        raise UserError(f"{source}: only {reconstruction.num_reg_images()} image(s) could "
                        "be registered (the photos need more overlap and texture; try "
                        "--matcher exhaustive or a larger --max-size)")
    return result


def check_cameras(reconstruction, database: Path, names: list[str],
                  seed: int = 0) -> dict[str, CameraCheck]:
    """A `CameraCheck` for every name (the unregistered ones say so)."""
    checks = {name: CameraCheck(name, registered=False) for name in names}
    images = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    for name, image in images.items():
        errors = []
        for point2d in image.points2D:
            if point2d.has_point3D():
                xyz = reconstruction.points3D[point2d.point3D_id].xyz
                projected = image.project_point(xyz)
                if projected is not None:
                    errors.append(np.linalg.norm(np.asarray(projected) - point2d.xy))
        checks[name] = CameraCheck(name, registered=True, points=len(errors),
                                   reprojection_px=float(np.mean(errors)) if errors else math.nan)
    for name, angles in _neighbour_disagreement(reconstruction, database, images, seed).items():
        checks[name].disagreement_deg = float(np.median(angles)) if angles else math.nan
        checks[name].neighbours = len(angles)
    return checks


def _neighbour_disagreement(reconstruction, database: Path, images: dict, seed: int):
    """name -> the angles (degrees) between its registered relative rotation and the two-view
    one to each of its NEIGHBOURS best-matched registered images. The two-view rotation is
    estimated again from the pair's verified matches with the model's refined cameras: the
    database's own came from the focal-length prior, which can be tens of percent off."""
    with _database(database) as db:
        ids = {image.image_id: image.name for image in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        pairs = []
        for pair_id, geometry in zip(pair_ids, geometries):
            first, second = (ids.get(i) for i in pycolmap.pair_id_to_image_pair(pair_id))
            if first in images and second in images and \
                    len(geometry.inlier_matches) >= MIN_PAIR_INLIERS:
                pairs.append((len(geometry.inlier_matches), first, second, geometry))
        best = {name: [] for name in images}
        for entry in sorted(pairs, key=lambda entry: entry[0], reverse=True):
            for name in entry[1:3]:
                if len(best[name]) < NEIGHBOURS:
                    best[name].append(entry)
        chosen = {(first, second): geometry for entries in best.values()
                  for _, first, second, geometry in entries}
        keypoints = {name: db.read_keypoints(images[name].image_id)[:, :2].astype(np.float64)
                     for name in {n for pair in chosen for n in pair}}
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = RELATIVE_POSE_MAX_ERROR
    ransac.random_seed = seed
    ransac.min_num_trials = RELATIVE_POSE_MIN_TRIALS
    angles = {}
    for (first, second), geometry in chosen.items():
        one, two = images[first], images[second]
        matches = geometry.inlier_matches
        estimate = pycolmap.estimate_relative_pose(
            reconstruction.cameras[one.camera_id], keypoints[first][matches[:, 0]],
            reconstruction.cameras[two.camera_id], keypoints[second][matches[:, 1]], ransac)
        if estimate is None:
            continue
        registered = (two.cam_from_world().rotation.matrix()
                      @ one.cam_from_world().rotation.matrix().T)
        two_view = estimate["cam2_from_cam1"].rotation.matrix()
        angles[(first, second)] = rotation_angle_deg(registered @ two_view.T)
    return {name: [angles[(e[1], e[2])] for e in entries if (e[1], e[2]) in angles]
            for name, entries in best.items()}


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """The angle of a 3×3 rotation matrix, in degrees."""
    # atan2 of sine and cosine: arccos alone loses precision near 0° (1e-6° at identity)
    r = np.asarray(rotation, np.float64)
    sine = 0.5 * np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    cosine = (np.trace(r) - 1.0) / 2.0
    return float(np.degrees(np.arctan2(sine, cosine)))


# ---------------------------------------------------------------------------------- stages


@contextlib.contextmanager
def _stage(seconds: dict, name: str):
    start = time.perf_counter()
    yield
    seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - start


@contextlib.contextmanager
def quiet_colmap(level: int = QUIET_LOG_LEVEL):
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


@contextlib.contextmanager
def _database(path: Path):
    db = pycolmap.Database.open(str(path))
    try:
        yield db
    finally:
        db.close()


def _extract(database: Path, image_dir: Path, names: list[str],
             options: SfmOptions) -> list[tuple[float, bool]]:
    """Features into the database; returns each camera's (focal prior, from EXIF)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    mode = pycolmap.CameraMode.PER_IMAGE if options.camera_per_image else pycolmap.CameraMode.SINGLE
    # Import once (cameras made here), then extract in batches so that the bar moves.
    with _database(database):  # creates the file
        pass
    pycolmap.import_images(str(database), str(image_dir), camera_mode=mode, image_names=names,
                           options=reader)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_size
    extraction.num_threads = options.threads
    batch = max(MIN_IMAGES_PER_CALL, math.ceil(len(names) / BAR_STEPS))
    with progress_bar(total=len(names), desc="extract", unit="img", disable=options.quiet,
                      leave=False) as bar:
        for start in range(0, len(names), batch):
            chunk = names[start:start + batch]
            pycolmap.extract_features(str(database), str(image_dir), image_names=chunk,
                                      camera_mode=mode, reader_options=reader,
                                      extraction_options=extraction,
                                      device=pycolmap.Device.cpu)
            bar.update(len(chunk))
    with _database(database) as db:
        return [(float(camera.mean_focal_length()), bool(camera.has_prior_focal_length))
                for camera in db.read_all_cameras()]


def _match(database: Path, pairs: list[tuple[str, str]], work: Path, options: SfmOptions,
           desc: str, guided: bool = False) -> None:
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.threads
    matching.guided_matching = guided
    verification = pycolmap.TwoViewGeometryOptions()
    if any(any(c.isspace() for c in name) for pair in pairs for name in pair):
        # COLMAP's pairs file splits its lines on spaces: such names go through its own
        # pair generators in one call (the bar moves once)
        with progress_bar(total=len(pairs), desc=desc, unit="pair", disable=options.quiet,
                          leave=False) as bar:
            names = {name for pair in pairs for name in pair}
            sequential = len(pairs) < len(names) * (len(names) - 1) // 2
            if sequential and not guided:
                pairing = pycolmap.SequentialPairingOptions()
                pairing.overlap = SEQUENTIAL_OVERLAP
                pairing.quadratic_overlap = False
                pycolmap.match_sequential(str(database), matching_options=matching,
                                          pairing_options=pairing,
                                          verification_options=verification,
                                          device=pycolmap.Device.cpu)
            else:
                pycolmap.match_exhaustive(str(database), matching_options=matching,
                                          verification_options=verification,
                                          device=pycolmap.Device.cpu)
            bar.update(len(pairs))
        return
    pairs_file = work / "pairs.txt"
    with progress_bar(total=len(pairs), desc=desc, unit="pair", disable=options.quiet,
                      leave=False) as bar:
        size = max(MIN_PAIRS_PER_CALL, math.ceil(len(pairs) / BAR_STEPS))
        for start in range(0, len(pairs), size):
            block = pairs[start:start + size]
            pairs_file.write_text("".join(f"{a} {b}\n" for a, b in block))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = str(pairs_file)
            pycolmap.match_image_pairs(str(database), matching_options=matching,
                                       pairing_options=pairing,
                                       verification_options=verification,
                                       device=pycolmap.Device.cpu)
            bar.update(len(block))
    pairs_file.unlink(missing_ok=True)


def _mapping_options(options: SfmOptions, names: list[str], relaxed: bool = False):
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.multiple_models = False
    mapping.num_threads = options.threads
    mapping.random_seed = options.seed
    mapping.image_names = list(names)
    if relaxed:
        for key, value in RETRY_OPTIONS.items():
            setattr(mapping.mapper, key, value)
    return mapping


def _map(database: Path, image_dir: Path, out: Path, names: list[str], options: SfmOptions,
         start_from: Path | None = None, relaxed: bool = False, desc: str = "map"):
    """The largest model incremental mapping builds (None: none could start)."""
    out.mkdir(parents=True, exist_ok=True)
    with progress_bar(total=len(names), desc=desc, unit="img", disable=options.quiet,
                      leave=False) as bar:
        def registered():
            bar.update(1)

        models = pycolmap.incremental_mapping(
            str(database), str(image_dir), str(out),
            options=_mapping_options(options, names, relaxed),
            input_path=str(start_from) if start_from else "",
            next_image_callback=registered)
    if not models:
        return None
    return max(models.values(), key=lambda model: model.num_reg_images())


def _retry(database, image_dir, work, reconstruction, names, retry, pairs, options):
    """The second pass of the module docstring; returns the new model (or the old one, when
    the pass registers nothing new)."""
    for name in retry:
        image = reconstruction.find_image_with_name(name)
        if image is not None and image.has_pose:
            reconstruction.deregister_frame(image.frame_id)
    if len(pairs) < len(names) * (len(names) - 1) // 2:  # the first pass matched sequentially
        done = set(pairs)
        extra = [(a, b) for a, b in itertools.combinations(names, 2)
                 if (a in retry or b in retry) and (a, b) not in done]
        if extra:
            _match(database, extra, work, options, "match again", guided=True)
    start = work / "checked"
    start.mkdir(parents=True, exist_ok=True)
    reconstruction.write(str(start))
    again = _map(database, image_dir, work / "retry", names, options, start_from=start,
                 relaxed=True, desc="map again")
    return again if again is not None else reconstruction


# ------------------------------------------------------------------- against known cameras


@dataclass
class CameraErrors:
    """Recovered cameras against known ones after the similarity that best maps their centres."""

    rotation_deg: np.ndarray
    """[N] angle between each aligned camera's rotation and the known one."""
    centre_fraction: np.ndarray
    """[N] distance between each aligned centre and the known one, over the known cameras'
    extent (the largest distance between two known centres)."""
    scale: float


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising Σ ‖s·R·source_i + t − target_i‖² (Umeyama 1991); [N, 3] each."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    a, b = source - mu_s, target - mu_t
    u, d, vt = np.linalg.svd(b.T @ a / len(source))
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / a.var(axis=0).sum())
    return scale, rotation, mu_t - scale * rotation @ mu_s


def align_cameras(recovered: np.ndarray, known: np.ndarray) -> CameraErrors:
    """recovered, known: [N, 4, 4] camera-to-world poses (OpenCV axes) of the same views."""
    scale, rotation, translation = umeyama(recovered[:, :3, 3], known[:, :3, 3])
    centres = scale * recovered[:, :3, 3] @ rotation.T + translation
    extent = max(np.linalg.norm(known[:, None, :3, 3] - known[None, :, :3, 3], axis=-1).max(),
                 1e-12)
    angles = [rotation_angle_deg(k[:3, :3].T @ rotation @ r[:3, :3])
              for r, k in zip(recovered, known)]
    return CameraErrors(np.array(angles), np.linalg.norm(centres - known[:, :3, 3], axis=1)
                        / extent, scale)

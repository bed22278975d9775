"""Headless rendering (EGL, no display): one frame, every pose of a course-format file, a
turntable GIF/MP4, a camera path (viewer.camera_path) as videos or PNG frames, or an image model
at any size. Every file is written atomically.

Colour conventions: `.npz` outputs hold the raw composite Σ wᵢcᵢ exactly as `nerf-train render`
(train.render.render_poses_file) saves it; images meant to be looked at (PNG, GIF, MP4) show the
composite over the model's background colour, as the window does.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
from pathlib import Path

import numpy as np

from export.format.conventions import psnr, view_intrinsics
from export.format.errors import (UserError, atomic_folder, atomic_path, check_folder_writable,
                                  check_writable)
from export.format.posefile import (poses_to_model_frame, read_poses_file, render_camera,
                                    write_posed_npz)
from export.format.runtime import DEFAULT_CHUNK
from viewer.camera_path import forward_spiral, is_forward
from viewer.compositor import Compositor
from viewer.display import MODES
from viewer.gl import create_context
from viewer.image_view import render_image
from viewer.pipeline import (Frame, RenderSettings, ScenePipeline, check_render_memory,
                             depth_image, orbit_camera, render_frame, to_uint8)

VIEWS = tuple(MODES)
"""What a headless picture can show: the window's display modes."""
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".gif", ".mp4")


# --- inputs ----------------------------------------------------------------------------------

def camera_pose(metadata: dict, azimuth: float | None = None, elevation: float | None = None,
                radius: float | None = None) -> np.ndarray:
    """[4, 4] c2w: the first training pose when no angle/radius is given; otherwise the orbit
    camera around scene_center that starts there, with the given azimuth/elevation (degrees,
    about the scene's up axis) and radius replacing its own."""
    if azimuth is None and elevation is None and radius is None:
        return np.asarray(metadata["poses"][0], dtype=np.float64)
    if radius is not None and not (math.isfinite(radius) and radius > 0):
        raise UserError(f"--radius must be a positive number, got {radius}")
    return orbit_camera(metadata, azimuth, elevation, radius).pose()


# --- outputs ---------------------------------------------------------------------------------

def write_png(path: str | Path, image: np.ndarray) -> Path:
    """[H, W, 3] float in [0, 1] -> 8-bit image file (format from the suffix), atomically."""
    from PIL import Image  # here: Pillow is a large share of `nerf-view --help`'s imports

    with atomic_path(path) as tmp:
        Image.fromarray(to_uint8(image)).save(tmp)
    return Path(path)


def check_video_output(path: str | Path) -> None:
    """Before any frame is rendered: the suffix is .gif or .mp4 (any case), the file can be
    written there, and an .mp4 has its encoder (imageio-ffmpeg, a declared dependency whose
    wheel ships ffmpeg). A one-line UserError otherwise; never a GIF in place of an MP4."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise UserError(f"{path}: a video is written as .gif or .mp4, not "
                        f"'{path.suffix or '(no suffix)'}'")
    check_writable(path)
    if path.suffix.lower() == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise UserError(f"{path}: writing .mp4 needs the Python package imageio-ffmpeg "
                        "(pip install imageio-ffmpeg), or give a .gif")


def even_frames(frames: list[np.ndarray]) -> np.ndarray:
    """[N, H, W, 3] with H and W padded up to even by repeating the last row/column: H.264's
    4:2:0 chroma needs even sizes, and padding keeps every rendered pixel."""
    stack = np.stack(frames)
    pad_h, pad_w = stack.shape[1] % 2, stack.shape[2] % 2
    if pad_h or pad_w:
        stack = np.pad(stack, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return stack


def write_video(path: str | Path, frames: list[np.ndarray], fps: float = 24.0) -> Path:
    """uint8 frames [H, W, 3] -> .gif (Pillow) or .mp4 (H.264 through imageio-ffmpeg; odd
    sizes padded to even), atomically. Returns the path written."""
    path = Path(path)
    check_video_output(path)
    if path.suffix.lower() == ".mp4":
        import imageio_ffmpeg  # here: only an .mp4 needs it (checked by check_video_output)

        stack = even_frames(frames)
        with atomic_path(path) as tmp:
            writer = imageio_ffmpeg.write_frames(
                str(tmp), (stack.shape[2], stack.shape[1]), fps=fps, codec="libx264",
                pix_fmt_out="yuv420p", macro_block_size=1, quality=8,
                ffmpeg_log_level="error")
            writer.send(None)  # start the encoder
            for frame in stack:
                writer.send(np.ascontiguousarray(frame))
            writer.close()
        return path
    from PIL import Image  # as in write_png

    images = [Image.fromarray(frame) for frame in frames]
    with atomic_path(path) as tmp:
        images[0].save(tmp, save_all=True, append_images=images[1:], loop=0,
                       duration=max(1, round(1000.0 / fps)), disposal=1)
    return path


def frame_picture(frame: Frame, view: str, near: float, far: float, background) -> np.ndarray:
    """[H, W, 3] float of one of the VIEWS, as the window draws it."""
    if view == "depth":
        return depth_image(frame.depth, near, far)
    if view == "opacity":
        return np.repeat(frame.opacity[..., None], 3, axis=-1)
    return frame.over(background)


# --- rendering -------------------------------------------------------------------------------

class HeadlessRenderer:
    """A scene model, an EGL context and the shared pipeline: `render(pose, H, W, K)` -> Frame.

    model: export.format.runtime.OnnxModel of a scene kind; settings: viewer.pipeline's
    (default: the exact render). Use as a context manager (frees the GL objects and the context).
    """

    def __init__(self, model, settings: RenderSettings = RenderSettings(), ctx=None):
        self.model = model
        self.metadata = model.metadata
        self.pipeline = ScenePipeline.for_model(model, settings)
        self._own_ctx = ctx is None
        self.ctx = create_context(require=430) if ctx is None else ctx
        self.compositor = Compositor(self.ctx)

    def render(self, pose, height: int | None = None, width: int | None = None, K=None) -> Frame:
        height = height or self.pipeline.train_hw[0]
        width = width or self.pipeline.train_hw[1]
        return render_frame(self.pipeline, self.compositor, pose, height, width, K)

    def close(self) -> None:
        self.compositor.release()
        if self._own_ctx:
            self.ctx.release()

    def __enter__(self) -> "HeadlessRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _size(metadata: dict, width: int | None, height: int | None) -> tuple[int, int]:
    """(height, width): the model's size where not given; one given keeps the aspect ratio."""
    H, W = int(metadata["height"]), int(metadata["width"])
    if width and not height:
        height = max(1, round(width * H / W))
    if height and not width:
        width = max(1, round(height * W / H))
    return (height or H), (width or W)


def _check_memory(model, settings: RenderSettings, height: int, width: int,
                  kept_per_pixel: int = 0) -> None:
    """Refuse a size or sample count that cannot fit before any work (check_render_memory)."""
    samples = settings.samples or int(model.metadata["n_samples"])
    check_render_memory(height, width, samples, settings.block_samples, kept_per_pixel,
                        "--width/--height/--samples")


def render_view_file(model, out: Path, width=None, height=None, azimuth=None, elevation=None,
                     radius=None, view: str = "rgb", settings: RenderSettings = RenderSettings()
                     ) -> Frame:
    """One frame of a scene model to an image file (PNG/JPEG)."""
    pose = camera_pose(model.metadata, azimuth, elevation, radius)
    height, width = _size(model.metadata, width, height)
    _check_memory(model, settings, height, width)
    with HeadlessRenderer(model, settings) as renderer:
        frame = renderer.render(pose, height, width)
        picture = frame_picture(frame, view, *renderer.pipeline.depth_shown,
                                renderer.pipeline.background)
    write_png(out, picture)
    ms = frame.times.milliseconds()
    print(f"{width}×{height}, {frame.samples_per_pixel} samples/pixel in {ms['total']:.0f} ms "
          f"(rays {ms['rays']:.0f}, inference {ms['inference']:.0f}, upload {ms['upload']:.0f}, "
          f"compositing {ms['compositing']:.0f}) -> {out}")
    return frame


def render_poses(model, poses, out: Path, width=None, height=None,
                 settings: RenderSettings = RenderSettings(), progress: bool = True) -> dict:
    """Render every pose of a course-format .npz (poses: its path, or what `read_poses_file`
    returned). out: a .npz (images/depth/opacity float32,
    poses, intrinsics: the layout of `nerf-train render`) or a folder (view_000.png, ...).

    Size and K come from the file when it has them (images, intrinsics), else from the model;
    width/height rescale them. Prints per-view PSNR when the file has images.
    Returns {"images", "depth", "opacity", "psnr" (list or None)}.
    """
    from export.format.progress import progress_bar  # here: tqdm is slow to import, and only these renders show bars

    metadata = model.metadata
    data = poses if isinstance(poses, dict) else read_poses_file(
        poses, metadata.get("background", (0.0, 0.0, 0.0)))
    K, source_hw = render_camera(data, metadata["intrinsics"],
                                 (metadata["height"], metadata["width"]))
    target_hw = source_hw
    if width or height:
        target_hw = _size({"height": source_hw[0], "width": source_hw[1]}, width, height)
        K = view_intrinsics(K, source_hw, target_hw)
    to_folder = out.suffix != ".npz"
    # every view's rgb, depth and opacity (float32) is kept for the .npz and the result
    _check_memory(model, settings, target_hw[0], target_hw[1], 20 * len(data["poses"]))
    if to_folder:
        check_folder_writable(out)
    compare = "images" in data and target_hw == source_hw
    images, depth, opacity, scores = [], [], [], []
    # a folder's views appear together at the end (atomic_folder): a failure leaves none;
    # an earlier run's views beyond this run's count are removed
    with HeadlessRenderer(model, settings) as renderer, \
            (atomic_folder(out, stale="view_[0-9][0-9][0-9]*.png") if to_folder
             else contextlib.nullcontext()) as folder:
        model_poses = poses_to_model_frame(data["poses"], metadata)
        for i, pose in enumerate(progress_bar(model_poses, desc="render", unit="view",
                                              disable=not progress)):
            frame = renderer.render(pose, target_hw[0], target_hw[1], K)
            images.append(frame.rgb)
            depth.append(frame.depth)
            opacity.append(frame.opacity)
            if to_folder:
                write_png(folder / f"view_{i:03d}.png",
                          frame.over(renderer.pipeline.background))
            if compare:
                scores.append(psnr(frame.rgb, data["images"][i]))
                print(f"view {i}: PSNR {scores[-1]:.2f} dB")
    result = {"images": np.stack(images), "depth": np.stack(depth),
              "opacity": np.stack(opacity)}
    if not to_folder:
        write_posed_npz(out, result["images"], data["poses"], K, depth=result["depth"],
                        opacity=result["opacity"])
    where = f"{out}/" if to_folder else str(out)
    if scores:
        print(f"mean PSNR {np.mean(scores):.2f} dB over {len(scores)} views -> {where}")
    else:
        if "images" in data and not compare:
            print("(no PSNR: rendered at another size than the file's images)")
        print(f"rendered {len(images)} views -> {where}")
    result["psnr"] = scores or None
    return result


def render_turntable(model, frames: int, out: Path, width=None, height=None, azimuth=None,
                     elevation=None, radius=None, view: str = "rgb", fps: float = 24.0,
                     settings: RenderSettings = RenderSettings(), progress: bool = True) -> Path:
    """`frames` views on a full circle about the scene's up axis around scene_center, at the
    first training pose's elevation and distance (or the given ones), starting at its azimuth
    (or `azimuth`), written as a GIF or MP4; for a forward-facing model, one turn of LLFF's
    spiral through its cameras (viewer.camera_path.forward_spiral). Returns the file written."""
    from export.format.progress import progress_bar  # as in render_poses

    if frames < 1:
        raise UserError(f"--turntable needs at least 1 frame, got {frames}")
    if is_forward(model.metadata):  # a forward-facing capture: LLFF's spiral instead
        if any(v is not None for v in (azimuth, elevation, radius)):
            raise UserError("--azimuth, --elevation and --radius orbit an object; a forward-"
                            "facing model's --turntable is the spiral through its cameras")
        poses = forward_spiral(model.metadata, frames, turns=1)
    else:
        camera = orbit_camera(model.metadata)
        start_pose = camera_pose(model.metadata, azimuth, elevation, radius)
        camera = type(camera).from_pose(start_pose, camera.target, camera.up)
        start, poses = camera.azimuth, []
        for k in range(frames):
            camera.azimuth = start + 360.0 * k / frames
            poses.append(camera.pose())
    height, width = _size(model.metadata, width, height)
    check_video_output(out)
    _check_memory(model, settings, height, width, 3 * frames)  # every frame's uint8 picture
    pictures = []
    with HeadlessRenderer(model, settings) as renderer:
        for k in progress_bar(range(frames), desc="turntable", unit="frame", disable=not progress):
            frame = renderer.render(poses[k], height, width)
            pictures.append(to_uint8(frame_picture(frame, view,
                                                   *renderer.pipeline.depth_shown,
                                                   renderer.pipeline.background)))
    written = write_video(out, pictures, fps)
    print(f"{frames} frames at {width}×{height} -> {written}")
    return written


def path_outputs(out: Path, views) -> list[tuple[str, Path | str]]:
    """Where a camera path's views go: the first view at `out`, each further one beside it as
    <stem>_<view><suffix> (video.mp4, video_depth.mp4, ...). A folder `out` (no suffix) holds
    numbered PNGs instead: 00000.png, ... for the first view, <view>_00000.png for the others;
    for a folder the second item is that file-name prefix ("", "depth_")."""
    if out.suffix == "":
        return [(view, "" if i == 0 else f"{view}_") for i, view in enumerate(views)]
    return [(view, out if i == 0 else out.with_name(f"{out.stem}_{view}{out.suffix}"))
            for i, view in enumerate(views)]


def check_path_outputs(out: Path, views) -> None:
    """Before anything renders: every video of `path_outputs` writable (check_video_output),
    or the folder creatable; one-line UserError otherwise."""
    if out.suffix == "":
        check_folder_writable(out)
        return
    for _, path in path_outputs(out, views):
        check_video_output(path)


def render_camera_path(model, path, out: Path, views=("rgb",),
                       settings: RenderSettings | None = None, progress: bool = True
                       ) -> list[Path]:
    """Every camera of `path` (viewer.camera_path.CameraPath, already at its render size) in
    each of `views` (VIEWS), written as GIF/MP4 videos at path.fps or as PNG frames in a
    folder (`path_outputs`). settings: None is RenderSettings() (the exact render). Returns
    the files written (the folder for frames)."""
    from export.format.progress import progress_bar  # as in render_poses

    settings = RenderSettings() if settings is None else settings
    height, width = path.hw
    to_folder = out.suffix == ""
    check_path_outputs(out, views)
    kept = 0 if to_folder else 3 * len(path) * len(views)  # every frame's uint8 pictures
    _check_memory(model, settings, height, width, kept)
    targets = path_outputs(out, views)
    pictures: dict[str, list[np.ndarray]] = {view: [] for view in views}
    # an earlier run's numbered frames (of any view) are removed, so that fewer frames into
    # the same folder leave exactly the new ones for a %05d assembly
    frame_names = [f"{prefix}[0-9][0-9][0-9][0-9][0-9]*.png"
                   for prefix in ("", *(f"{view}_" for view in VIEWS))]
    with HeadlessRenderer(model, settings) as renderer, \
            (atomic_folder(out, stale=frame_names) if to_folder
             else contextlib.nullcontext()) as folder:
        near, far = renderer.pipeline.depth_shown
        for i in progress_bar(range(len(path)), desc="camera path", unit="frame",
                      disable=not progress):
            frame = renderer.render(path.poses[i], height, width, path.intrinsics[i])
            for view, target in targets:
                picture = frame_picture(frame, view, near, far, renderer.pipeline.background)
                if to_folder:
                    write_png(folder / f"{target}{i:05d}.png", picture)
                else:
                    pictures[view].append(to_uint8(picture))
    written = [out] if to_folder else [write_video(target, pictures[view], path.fps)
                                       for view, target in targets]
    print(f"{len(path)} frames at {width}×{height}, {path.fps:g} fps -> "
          f"{', '.join(str(p) for p in written)}")
    return written


def render_image_file(model, out: Path, width=None, height=None,
                      chunk: int = DEFAULT_CHUNK) -> np.ndarray:
    """An image model evaluated on a width × height grid over [0, 1]² (default: the fitted
    size) and written as an image file. Returns the [H, W, 3] float32 render."""
    height, width = _size(model.metadata, width, height)
    check_render_memory(height, width, 1, chunk, 0, "--width/--height")
    check_writable(out)
    image = render_image(model, width, height, chunk)
    write_png(out, image)
    print(f"{width}×{height} -> {out}")
    return image

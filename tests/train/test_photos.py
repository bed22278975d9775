"""train.photos: photos turned upright with their EXIF focal length kept, video frames with the
blurred ones dropped, and the inputs refused by name."""

from __future__ import annotations

from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
from PIL import Image, ImageFilter

from export.format.errors import UserError
from train.photos import (ORIENTATION_TAG, extract_frames, laplacian_variance, list_photos,
                          prepare_photos)

pycolmap = pytest.importorskip("pycolmap", reason="pycolmap is not installed (the [train] extra)")

EXIF_IFD, FOCAL_35MM = 0x8769, 0xA405


def noise_image(width: int, height: int, seed: int = 0) -> Image.Image:
    rng = np.random.default_rng(seed)
    coarse = rng.random((height // 8 + 1, width // 8 + 1, 3))
    big = np.kron(coarse, np.ones((8, 8, 1)))[:height, :width]
    return Image.fromarray((big * 255).astype(np.uint8)).filter(ImageFilter.GaussianBlur(1.5))


def exif_photo(path: Path, image: Image.Image, orientation: int = 1, focal_35mm: int | None = 28):
    exif = Image.Exif()
    exif[ORIENTATION_TAG] = orientation
    if focal_35mm is not None:
        exif.get_ifd(EXIF_IFD)[FOCAL_35MM] = focal_35mm
    image.save(path, exif=exif, quality=95)
    return path


def test_a_rotated_photo_is_written_upright_and_keeps_its_focal_length_prior(tmp_path):
    image = noise_image(200, 120)
    source = tmp_path / "in"
    source.mkdir()
    for i in range(3):
        exif_photo(source / f"p{i}.jpg", image, orientation=6)  # display: turned 90° clockwise
    out = tmp_path / "out"
    out.mkdir()
    prepared = prepare_photos(list_photos(source), out, quiet=True)
    assert prepared.rotated == ["p0.jpg", "p1.jpg", "p2.jpg"]
    assert prepared.sizes == [(120, 200)] * 3
    with Image.open(out / "p0.jpg") as written:
        assert written.getexif().get(ORIENTATION_TAG) == 1
        upright = np.asarray(written.convert("RGB"), np.float32)
    expected = np.asarray(image.transpose(Image.Transpose.ROTATE_270), np.float32)
    assert np.abs(upright - expected).mean() < 4.0  # JPEG twice, atol in 8-bit levels
    camera = pycolmap.infer_camera_from_image(str(out / "p0.jpg"))
    assert camera.has_prior_focal_length
    assert (camera.width, camera.height) == (120, 200)
    guess = 1.2 * 200  # COLMAP's focal without EXIF
    assert abs(camera.mean_focal_length() - guess) > 20, camera


def test_without_exif_focal_colmap_guesses(tmp_path):
    path = exif_photo(tmp_path / "plain.jpg", noise_image(200, 120), focal_35mm=None)
    camera = pycolmap.infer_camera_from_image(str(path))
    assert not camera.has_prior_focal_length
    np.testing.assert_allclose(camera.mean_focal_length(), 240.0, rtol=1e-6)


def test_upright_photos_are_copied_byte_for_byte(tmp_path):
    source, out = tmp_path / "in", tmp_path / "out"
    source.mkdir()
    out.mkdir()
    for i in range(3):
        exif_photo(source / f"IMG_{i}.JPG", noise_image(64, 48, seed=i))
    prepared = prepare_photos(list_photos(source), out, quiet=True)
    assert prepared.names == ["IMG_0.JPG", "IMG_1.JPG", "IMG_2.JPG"] and not prepared.rotated
    for name in prepared.names:
        assert (out / name).read_bytes() == (source / name).read_bytes()


@pytest.mark.parametrize("case, words", [
    ("empty", ["no photos"]),
    ("two", ["2 photos", "at least 3"]),
    ("text", ["bad.jpg", "not a readable image"]),
    ("sizes", ["c.png", "one shared camera needs one size", "--camera-per-image"]),
    ("missing", ["does not exist"]),
])
def test_bad_photo_folders_are_refused_by_name(tmp_path, case, words):
    folder = tmp_path / "photos"
    folder.mkdir()
    if case == "two":
        for name in ("a.png", "b.png"):
            noise_image(32, 24).save(folder / name)
    if case == "text":
        for name in ("a.png", "b.png"):
            noise_image(32, 24).save(folder / name)
        (folder / "bad.jpg").write_text("not a picture")
    if case == "sizes":
        for name in ("a.png", "b.png"):
            noise_image(32, 24).save(folder / name)
        noise_image(40, 24).save(folder / "c.png")
    if case == "empty":
        (folder / "notes.txt").write_text("x")
    if case == "missing":
        folder = tmp_path / "nowhere"
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(UserError) as error:
        prepare_photos(list_photos(folder), out, quiet=True)
    for word in words:
        assert word in str(error.value), str(error.value)


def test_mixed_sizes_are_fine_with_a_camera_per_image(tmp_path):
    folder, out = tmp_path / "photos", tmp_path / "out"
    folder.mkdir()
    out.mkdir()
    for name, width in (("a.png", 32), ("b.png", 40), ("c.png", 48)):
        noise_image(width, 24).save(folder / name)
    prepared = prepare_photos(list_photos(folder), out, one_size=False, quiet=True)
    assert [size[0] for size in prepared.sizes] == [32, 40, 48]


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> Path:
    height, width = frames[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(str(path), (width, height), fps=fps, quality=9,
                                         macro_block_size=1, output_params=["-g", "1"])
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()
    return path


def test_video_frames_keep_the_sharpest_of_each_slot(tmp_path):
    base = np.asarray(noise_image(160, 96), np.uint8)
    frames = []
    for i in range(20):  # 2 s at 10 fps, the picture sliding right; frame 5 smeared
        frame = np.roll(base, 2 * i, axis=1)
        if i == 5:
            frame = np.asarray(Image.fromarray(frame).filter(ImageFilter.BoxBlur(6)))
        frames.append(frame)
    video = write_video(tmp_path / "my walk.mp4", frames, fps=10)
    out = tmp_path / "frames"
    out.mkdir()
    prepared = extract_frames(video, out, fps=2, quiet=True)
    # no spaces in frame names (COLMAP's pair lists split on them)
    assert prepared.names == [f"my_walk_{i:05d}.jpg" for i in range(1, 5)]
    assert sorted(p.name for p in out.iterdir()) == prepared.names
    sharpness = [laplacian_variance(np.asarray(Image.open(out / n).convert("L")))
                 for n in prepared.names]
    blurred = laplacian_variance(frames[5].mean(axis=2))
    assert min(sharpness) > 3 * blurred, (sharpness, blurred)  # slot 2 (frames 5–9) kept a sharp one


def test_a_video_of_one_blurred_slot_drops_it(tmp_path):
    base = np.asarray(noise_image(160, 96), np.uint8)
    smeared = np.asarray(Image.fromarray(base).filter(ImageFilter.BoxBlur(8)))
    frames = [base] * 5 + [smeared] * 5 + [base] * 10
    out = tmp_path / "frames"
    out.mkdir()
    prepared = extract_frames(write_video(tmp_path / "v.mp4", frames, 10), out, 2, quiet=True)
    assert len(prepared.names) == 3 and "walk" not in "".join(prepared.names)
    assert len(prepared.dropped) == 1 and "v_00002.jpg (blurred" in prepared.dropped[0]
    assert sorted(p.name for p in out.iterdir()) == prepared.names  # the blurred one removed


def test_a_file_that_is_no_video_is_refused(tmp_path):
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\x00not a video" * 100)
    out = tmp_path / "frames"
    out.mkdir()
    with pytest.raises(UserError, match="clip.mp4: ffmpeg"):
        extract_frames(video, out, 2, quiet=True)


def test_laplacian_variance_ranks_sharp_above_blurred():
    sharp = np.asarray(noise_image(64, 64).convert("L"), np.float32)
    blurred = np.asarray(noise_image(64, 64).convert("L").filter(ImageFilter.BoxBlur(3)),
                         np.float32)
    assert laplacian_variance(sharp) > 2 * laplacian_variance(blurred)
    assert laplacian_variance(np.zeros((8, 8))) == 0.0

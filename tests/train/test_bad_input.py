"""The bad-input battery of `nerf-train` (issue 15): every reader of scene, image, make-scene,
render and eval fed zero-byte, truncated and wrong-type files, NaN and infinities, non-rigid
poses and count mismatches; outputs that cannot be written (a folder that is a file, a full
disk). Each refusal: exit 2, one line naming the file and the problem, no traceback, nothing
left in the output folder, an earlier output there untouched. Odd inputs that are fine (paths
with spaces and non-ASCII characters, 8/16-bit greyscale PNGs) must work.

main(argv) runs in-process (tests/conftest.py's `battery` helpers); two cases run a subprocess
to show the whole command ends without a traceback. The fixtures are built once per module.
"""

import json
import math
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from train.checkpoint import save_checkpoint
from train.cli import main
from train.data import load_scene, save_course_npz
from train.images import load_image
from train.models import NerfConfig, NerfMLP
from train.procedural import make_procedural_scene

TINY = ["--samples", "8", "--width", "32", "--rays-per-batch", "64", "--quiet"]
BAD_FILES = ("zero-byte", "truncated", "wrong-type")


@pytest.fixture(scope="module")
def root(tmp_path_factory, battery):
    """The module's folder, under a name with spaces and non-ASCII characters: every command
    that succeeds below does so there."""
    folder = tmp_path_factory.mktemp("bad-input") / battery.ODD_NAME
    folder.mkdir()
    return folder


@pytest.fixture(scope="module")
def scene_npz(root):
    path = root / "scène.npz"
    save_course_npz(make_procedural_scene(size=16, views=6), path)
    return path


@pytest.fixture(scope="module")
def arrays(scene_npz):
    with np.load(scene_npz) as archive:
        return {key: archive[key] for key in archive.files}


@pytest.fixture(scope="module")
def checkpoint(root):
    """An untrained 32-wide NeRF of the procedural scene's cameras under the odd folder name
    (a training run costs seconds; tests/train/test_robustness.py trains)."""
    scene = make_procedural_scene(size=16, views=6)
    render_config = {"near": scene.near, "far": scene.far, "n_samples": 8, "height": 16,
                     "width": 16, "intrinsics": scene.intrinsics.tolist(),
                     "poses": scene.poses.tolist(), "background": [0.0, 0.0, 0.0]}
    torch.manual_seed(0)
    path = root / "run" / "checkpoint.pt"
    path.parent.mkdir()
    save_checkpoint(path, kind="nerf", iteration=1, render_config=render_config,
                    model=NerfMLP(NerfConfig(width=32, color_width=16)))
    return path


@pytest.fixture(scope="module")
def synthetic(root, module_scene_folders):
    """The nerf_synthetic folder of tests/train/conftest.py, copied under the odd name."""
    return shutil.copytree(module_scene_folders.nerf_synthetic, root / "synthétique")


def _npz(folder, name, **arrays):
    path = folder / f"{name}.npz"
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    return path


def _changed(arrays, **changes):
    out = {key: value.copy() for key, value in arrays.items()}
    for key, change in changes.items():
        if change is None:
            del out[key]
        else:
            out[key] = change(out[key])
    return out


def _set(index, value):
    def change(array):
        array = array.astype(np.float32)
        array[index] = value
        return array
    return change


SCENE_NPZ_CASES = {  # name -> (changes to the good arrays, words the error must hold)
    "nan-image": ({"images": _set((2, 3, 4, 0), np.nan)}, ["'images'", "NaN"]),
    "inf-image": ({"images": _set((0, 0, 0, 1), np.inf)}, ["'images'", "NaN or infinite"]),
    "image-out-of-range": ({"images": lambda a: a * 3.0}, ["'images'", "[0, 1]"]),
    "image-wrong-shape": ({"images": lambda a: a[..., 0]}, ["'images'", "shape"]),
    "nan-pose": ({"poses": _set((1, 0, 3), np.nan)}, ["pose 1", "NaN"]),
    "inf-pose": ({"poses": _set((4, 2, 2), -np.inf)}, ["pose 4", "NaN or infinite"]),
    "scaled-pose": ({"poses": lambda a: np.concatenate([a[:, :3] * [[2.0], [2.0], [2.0]],
                                                         a[:, 3:]], 1)}, ["pose 0", "rigid"]),
    "sheared-pose": ({"poses": _set((3, 0, 1), 0.5)}, ["pose 3", "rigid"]),
    "nan-intrinsics": ({"intrinsics": _set((0, 2), np.nan)}, ["intrinsics", "finite"]),
    "inf-intrinsics": ({"intrinsics": _set((1, 1), np.inf)}, ["intrinsics", "finite"]),
    "negative-focal": ({"intrinsics": _set((0, 0), -20.0)}, ["intrinsics", "fx, fy > 0"]),
    "intrinsics-shape": ({"intrinsics": lambda a: a[:2]}, ["intrinsics", "3x3"]),
    "fewer-poses": ({"poses": lambda a: a[:-1]}, ["5 poses for 6 images"]),
    "no-intrinsics": ({"intrinsics": None}, ["wrong keys"]),
    "nan-near": ({"near": lambda a: np.float32(np.nan)}, ["'near'"]),
    "near-beyond-far": ({"near": lambda a: np.float32(5.0)}, ["near 5", "far"]),
}


@pytest.mark.parametrize("case", BAD_FILES)
def test_scene_refuses_a_broken_npz(root, scene_npz, battery, capsys, case):
    bad = battery.broken_files(scene_npz, root / "broken-npz")[case]
    earlier = battery.Earlier(root / f"out-{case}" / "notes.txt")
    battery.refused(capsys, lambda: main(["scene", str(bad), "--out", str(earlier.path.parent),
                                          *TINY]), str(bad), "npz")
    earlier.untouched()


@pytest.mark.parametrize("case", sorted(SCENE_NPZ_CASES))
def test_scene_refuses_bad_values_in_an_npz(root, arrays, battery, capsys, case):
    changes, words = SCENE_NPZ_CASES[case]
    bad = _npz(root / "bad-values", case, **_changed(arrays, **changes)) if case else None
    earlier = battery.Earlier(root / f"out-{case}" / "notes.txt")
    battery.refused(capsys, lambda: main(["scene", str(bad), "--out", str(earlier.path.parent),
                                          *TINY]), str(bad), *words)
    earlier.untouched()


def test_scene_refuses_npy_and_pickles(root, arrays, battery, capsys):
    npy = root / "single.npz"
    np.save(root / "single.npy", arrays["images"])
    (root / "single.npy").rename(npy)
    battery.refused(capsys, lambda: main(["scene", str(npy), *TINY]), str(npy), ".npy")
    pickled = _npz(root, "pickled", images=np.array([{"a": 1}], dtype=object),
                   poses=arrays["poses"], intrinsics=arrays["intrinsics"])
    battery.refused(capsys, lambda: main(["scene", str(pickled), *TINY]), str(pickled), "pickled")


def _blender_copy(synthetic, folder, name):
    target = folder / name
    shutil.copytree(synthetic, target)
    return target


def _edit_json(path, edit):
    content = json.loads(path.read_text())
    edit(content)
    path.write_text(json.dumps(content))  # allow_nan: NaN is written as the literal NaN


def _frame(index, key, value):
    def edit(content):
        content["frames"][index][key] = value
    return edit


def _matrix(index, row, column, value):
    def edit(content):
        content["frames"][index]["transform_matrix"][row][column] = value
    return edit


def _top(key, value):
    def edit(content):
        if value is None:
            content.pop(key)
        else:
            content[key] = value
    return edit


BLENDER_JSON_CASES = {  # edits of transforms_train.json -> words the error must hold
    "no-frames": (_top("frames", None), ["'frames'"]),
    "empty-frames": (_top("frames", []), ["'frames' is empty"]),
    "no-matrix": (lambda c: c["frames"][1].pop("transform_matrix"), ["frame 1",
                                                                     "transform_matrix"]),
    "nan-matrix": (_matrix(2, 0, 3, math.nan), ["frame 2", "NaN"]),
    "inf-matrix": (_matrix(0, 1, 1, math.inf), ["frame 0", "NaN or infinite"]),
    "scaled-matrix": (_matrix(3, 0, 0, 3.0), ["frame 3", "rigid"]),
    "matrix-wrong-shape": (_frame(1, "transform_matrix", [[1, 0, 0]]), ["frame 1", "4x4"]),
    "nan-angle": (_top("camera_angle_x", math.nan), ["camera_angle_x"]),
    "negative-angle": (_top("camera_angle_x", -0.5), ["camera_angle_x"]),
    "no-focal": (_top("camera_angle_x", None), ["no focal length"]),
    "missing-image": (_frame(0, "file_path", "./train/nowhere"), ["frame 0", "missing image"]),
    "distortion": (_top("k1", 0.1), ["distortion k1"]),
}


@pytest.mark.parametrize("case", ["json-is-a-list", *sorted(BLENDER_JSON_CASES)])
def test_scene_refuses_a_bad_transforms_json(root, synthetic, battery, capsys, case):
    folder = _blender_copy(synthetic, root / "bad-json", case)
    json_path = folder / "transforms_train.json"
    if case == "json-is-a-list":
        json_path.write_text("[]")
        words = ["a transforms file is a JSON object"]
    else:
        edit, words = BLENDER_JSON_CASES[case]
        _edit_json(json_path, edit)
    earlier = battery.Earlier(root / f"out-{case}" / "notes.txt")
    battery.refused(capsys, lambda: main(["scene", str(folder), "--out", str(earlier.path.parent),
                                          *TINY]), "transforms_train.json", *words)
    earlier.untouched()


@pytest.mark.parametrize("case", BAD_FILES)
@pytest.mark.parametrize("which", ["json", "png"])
def test_scene_refuses_a_broken_json_or_png_in_a_folder(root, synthetic, battery, capsys, case,
                                                       which):
    folder = _blender_copy(synthetic, root / f"broken-{which}", case)
    good = folder / ("transforms_train.json" if which == "json" else "train/r_2.png")
    bad = battery.broken_files(good, root / f"broken-{which}-files")[case]
    shutil.copy(bad, good)
    battery.refused(capsys, lambda: main(["scene", str(folder), *TINY]), str(good.name),
                    *(["JSON"] if which == "json" else ["frame 2"]))


def test_scene_refuses_a_truncated_jpeg(root, module_scene_folders, battery, capsys):
    folder = shutil.copytree(module_scene_folders.nerfstudio, root / "nerfstudio-truncated")
    image = folder / "images" / "frame_00002.jpg"
    image.write_bytes(image.read_bytes()[:200])
    battery.refused(capsys, lambda: main(["scene", str(folder), *TINY]), "frame_00002.jpg",
                    "truncated")


def test_scene_refuses_a_train_filename_that_no_frame_has(root, module_scene_folders, battery,
                                                          capsys):
    folder = shutil.copytree(module_scene_folders.nerfstudio, root / "nerfstudio-count")
    _edit_json(folder / "transforms.json",
               lambda c: c["train_filenames"].append("images/frame_09999.jpg"))
    battery.refused(capsys, lambda: main(["scene", str(folder), *TINY]), "transforms.json",
                    "frame_09999.jpg")


# 8/16-bit × grey, grey+alpha, RGB, RGBA: what Pillow writes of each, as the loader must read it
PNG_MODES = {
    "L": (lambda g: Image.fromarray(g[..., 0]), 255),
    "LA": (lambda g: Image.fromarray(np.stack([g[..., 0], g[..., 3]], -1), "LA"), 255),
    "I;16": (lambda g: Image.fromarray(g[..., 0].astype(np.uint16) * 257), 65535),
    "RGB": (lambda g: Image.fromarray(g[..., :3]), 255),
    "RGBA": (lambda g: Image.fromarray(g), 255),
}


@pytest.mark.parametrize("mode", sorted(PNG_MODES))
def test_a_blender_folder_reads_every_png_mode_right(root, synthetic, mode):
    # issue 15 item 11: 16-bit greyscale read with ~32 % of pixels wrong, exit 0
    make, _ = PNG_MODES[mode]
    folder = _blender_copy(synthetic, root / "png-modes", mode)
    rgba = {}
    for png in sorted((folder / "train").glob("*.png")):
        pixels = np.asarray(Image.open(png).convert("RGBA"))
        grey = mode in ("L", "LA", "I;16")
        if grey:
            pixels = np.concatenate([np.repeat(pixels[..., :1], 3, -1), pixels[..., 3:]], -1)
        if mode in ("L", "I;16", "RGB"):
            pixels = np.concatenate([pixels[..., :3], np.full_like(pixels[..., :1], 255)], -1)
        make(pixels).save(png)
        assert Image.open(png).mode == mode
        rgba[png.stem] = pixels.astype(np.float32) / 255.0
    scene = load_scene(folder, background="white")
    for i, name in enumerate(scene.names):
        want = rgba[name.split("/")[-1]]
        expected = want[..., :3] * want[..., 3:] + (1.0 - want[..., 3:])
        np.testing.assert_allclose(scene.images[i], expected, atol=1e-6, rtol=0)


def test_scene_refuses_a_size_that_cannot_fit_in_memory(scene_npz, synthetic, battery, capsys):
    for data in (scene_npz, synthetic, "procedural"):
        battery.refused(capsys, lambda: main(["scene", str(data), "--size", "100000", *TINY]),
                        "--size 100000", "GiB")


def test_scene_refuses_a_step_that_cannot_fit_in_memory(scene_npz, battery, capsys, tmp_path):
    # issue 15 item 14: a torch allocation traceback after the first checkpoint was written
    battery.refused(capsys, lambda: main(["scene", str(scene_npz), "--out", str(tmp_path / "run"),
                                          *TINY, "--samples", "100000000"]),
                    "--samples 100000000", "GiB")
    assert not (tmp_path / "run").exists()


def test_scene_refuses_an_out_under_a_file_and_a_full_disk(root, scene_npz, battery, capsys):
    out = battery.under_a_file(root / "scene-under-a-file", "run")
    battery.refused(capsys, lambda: main(["scene", str(scene_npz), "--out", str(out), *TINY]),
                    str(out))
    with battery.full_disk(root / "scene-full-disk", keep=("notes.txt",)) as earlier:
        folder = earlier["notes.txt"].path.parent
        battery.refused(capsys, lambda: main(["scene", str(scene_npz), "--out", str(folder),
                                              "--overwrite", *TINY, "--iterations", "2"]),
                        "checkpoint.pt")
        earlier["notes.txt"].untouched()


# ---------------------------------------------------------------------------- image


@pytest.fixture(scope="module")
def picture(root):
    path = root / "bild.png"
    Image.fromarray(np.arange(8 * 12 * 3, dtype=np.uint8).reshape(8, 12, 3)).save(path)
    return path


@pytest.mark.parametrize("case", BAD_FILES)
@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_image_refuses_a_broken_picture(root, picture, battery, capsys, case, suffix):
    good = root / f"good{suffix}"
    Image.open(picture).save(good)
    bad = battery.broken_files(good, root / f"broken-image{suffix}")[case]
    earlier = battery.Earlier(root / f"image-out-{case}{suffix}" / "notes.txt")
    battery.refused(capsys, lambda: main(["image", str(bad), "--out", str(earlier.path.parent),
                                          "--quiet"]), str(bad))
    earlier.untouched()


def test_image_refuses_nan_in_a_float_tiff(root, battery, capsys):
    path = root / "nan.tif"
    pixels = np.full((4, 4), 0.5, np.float32)
    pixels[1, 2] = np.nan
    Image.fromarray(pixels, "F").save(path)
    battery.refused(capsys, lambda: main(["image", str(path), "--quiet"]), str(path), "NaN")


def test_image_reads_a_16_bit_greyscale_png(root):
    path = root / "grey16.png"
    values = np.arange(0, 65536, 4096, dtype=np.uint16).reshape(4, 4)
    Image.fromarray(values).save(path)
    np.testing.assert_allclose(load_image(path), np.repeat(values[..., None] / 65535.0, 3, -1),
                               atol=1e-6, rtol=0)


def test_image_refuses_an_out_under_a_file_and_a_full_disk(root, picture, battery, capsys):
    out = battery.under_a_file(root / "image-under-a-file", "run")
    battery.refused(capsys, lambda: main(["image", str(picture), "--out", str(out), "--quiet",
                                          "--iterations", "2"]), str(out))
    with battery.full_disk(root / "image-full-disk", keep=("checkpoint.pt",)) as earlier:
        folder = earlier["checkpoint.pt"].path.parent
        battery.refused(capsys, lambda: main(["image", str(picture), "--out", str(folder),
                                              "--quiet", "--iterations", "2"]), str(folder))
        earlier["checkpoint.pt"].untouched()


# ---------------------------------------------------------------------------- make-scene


def test_make_scene_refuses_unwritable_outputs_and_keeps_the_earlier_file(root, battery,
                                                                          capsys):
    out = battery.under_a_file(root / "make-under-a-file", "scene.npz")
    battery.refused(capsys, lambda: main(["make-scene", str(out), "--size", "8", "--views", "2"]),
                    str(out), "is a file")
    folder = root / "make-folder.npz"
    folder.mkdir()
    battery.refused(capsys, lambda: main(["make-scene", str(folder), "--size", "8"]),
                    str(folder), "is a folder")
    earlier = battery.Earlier(root / "make-earlier" / "scene.npz")
    battery.refused(capsys, lambda: main(["make-scene", str(earlier.path), "--size", "100000"]),
                    "--size 100000", "GiB")
    earlier.untouched()
    with battery.full_disk(root / "make-full-disk", keep=("scene.npz",)) as kept:
        battery.refused(capsys, lambda: main(["make-scene", str(kept["scene.npz"].path),
                                              "--size", "64", "--views", "8"]),
                        "scene.npz", "cannot write")
        kept["scene.npz"].untouched()


def test_make_scene_writes_under_an_odd_name(root):
    path = root / "nouvelle scène.npz"
    assert main(["make-scene", str(path), "--size", "8", "--views", "2"]) == 0
    assert load_scene(path).images.shape == (2, 8, 8, 3)


# ---------------------------------------------------------------------------- render, eval


@pytest.fixture(scope="module")
def broken_checkpoints(root, checkpoint, battery):
    files = battery.broken_files(checkpoint, root / "broken-checkpoints",
                                 wrong=battery.npz_bytes())
    payload = torch.load(checkpoint, weights_only=True)
    for name, content in (("a-list", [1, 2, 3]), ("newer-format", {**payload, "format": 99}),
                          ("no-render-config", {k: v for k, v in payload.items()
                                                if k != "render_config"})):
        path = root / "broken-checkpoints" / name / "checkpoint.pt"
        path.parent.mkdir(parents=True)
        torch.save(content, path)
        files[name] = path
    return files


CHECKPOINT_WORDS = {"zero-byte": "not a readable checkpoint",
                    "truncated": "not a readable checkpoint",
                    "wrong-type": "not a readable checkpoint", "a-list": "not a nerf-onnx",
                    "newer-format": "format 99", "no-render-config": "render_config"}


@pytest.mark.parametrize("case", sorted(CHECKPOINT_WORDS))
@pytest.mark.parametrize("command", ["render", "eval"])
def test_render_and_eval_refuse_a_broken_checkpoint(root, scene_npz, broken_checkpoints,
                                                    battery, capsys, case, command):
    bad = broken_checkpoints[case]
    earlier = battery.Earlier(root / f"{command}-{case}" / "renders.npz")
    argv = (["render", str(bad), "--poses", str(scene_npz), "--out", str(earlier.path)]
            if command == "render" else
            ["eval", str(bad), str(scene_npz), "--out", str(earlier.path.parent)])
    battery.refused(capsys, lambda: main([*argv, "--quiet"]), str(bad), CHECKPOINT_WORDS[case])
    earlier.untouched()


POSES_CASES = {  # poses-file cases: (changes to the scene's arrays, words)
    name: SCENE_NPZ_CASES[name] for name in (
        "nan-pose", "inf-pose", "scaled-pose", "sheared-pose", "nan-intrinsics",
        "negative-focal", "nan-image", "fewer-poses")}
POSES_CASES["no-poses"] = ({"poses": None}, ["no 'poses'"])


@pytest.mark.parametrize("case", [*BAD_FILES, *sorted(POSES_CASES)])
def test_render_refuses_a_bad_poses_file(root, checkpoint, scene_npz, arrays, battery, capsys,
                                         case):
    if case in BAD_FILES:
        bad, words = battery.broken_files(scene_npz, root / "broken-poses")[case], ["npz"]
    else:
        changes, words = POSES_CASES[case]
        bad = _npz(root / "bad-poses", case, **_changed(arrays, **changes))
    earlier = battery.Earlier(root / f"render-poses-{case}" / "renders.npz")
    battery.refused(capsys, lambda: main(["render", str(checkpoint), "--poses", str(bad),
                                          "--out", str(earlier.path), "--quiet"]),
                    str(bad), *words)
    earlier.untouched()


def test_render_refuses_unwritable_outputs_before_rendering(root, checkpoint, arrays,
                                                           battery, capsys):
    one_view = _npz(root / "one-view", "poses", poses=arrays["poses"][:1])
    render = ["render", str(checkpoint), "--poses", str(one_view), "--quiet", "--out"]
    out = battery.under_a_file(root / "render-under-a-file", "renders.npz")
    battery.refused(capsys, lambda: main([*render, str(out)]), str(out), "is a file")
    folder = root / "render-folder.npz"
    folder.mkdir()
    battery.refused(capsys, lambda: main([*render, str(folder)]), str(folder), "is a folder")
    with battery.full_disk(root / "render-full-disk", keep=("renders.npz",)) as kept:
        battery.refused(capsys, lambda: main([*render, str(kept["renders.npz"].path)]),
                        "renders.npz", "cannot write")
        kept["renders.npz"].untouched()


def test_render_and_eval_work_under_an_odd_name(root, checkpoint, scene_npz):
    assert main(["render", str(checkpoint), "--poses", str(scene_npz), "--out",
                 str(root / "rendus é.npz"), "--quiet"]) == 0
    assert np.load(root / "rendus é.npz")["images"].shape == (6, 16, 16, 3)


def test_eval_refuses_bad_data_and_an_unwritable_out_before_rendering(root, checkpoint,
                                                                      arrays, battery, capsys):
    bad = _npz(root / "eval-bad", "nan", **_changed(arrays, images=_set((0, 1, 1, 1), np.nan)))
    battery.refused(capsys, lambda: main(["eval", str(checkpoint), str(bad), "--quiet"]),
                    str(bad), "NaN")
    out = battery.under_a_file(root / "eval-under-a-file", "eval")
    battery.refused(capsys, lambda: main(["eval", str(checkpoint), "procedural", "--size", "16",
                                          "--out", str(out), "--quiet"]), str(out))
    one_view = _npz(root / "eval-one-view", "scene", **_changed(
        arrays, images=lambda a: a[:1], poses=lambda a: a[:1]))
    with battery.full_disk(root / "eval-full-disk", keep=("notes.txt",)) as kept:
        battery.refused(capsys, lambda: main(["eval", str(checkpoint), str(one_view), "--out",
                                              str(kept["notes.txt"].path.parent), "--quiet"]),
                        "cannot write")
        kept["notes.txt"].untouched()


@pytest.fixture(scope="module")
def foreign_onnx(root, battery):
    return battery.foreign_onnx(root / "other project.onnx")


@pytest.mark.parametrize("case", ["zero-byte", "truncated", "wrong-type", "foreign"])
def test_eval_refuses_an_onnx_that_is_not_a_model_of_ours(root, foreign_onnx, battery, capsys,
                                                           case):
    bad = (foreign_onnx if case == "foreign" else
           battery.broken_files(foreign_onnx, root / "broken-onnx")[case])
    battery.refused(capsys, lambda: main(["eval", str(bad), "procedural", "--quiet"]), str(bad),
                    "nerf-onnx" if case == "foreign" else "ONNX")


def test_end_to_end_no_traceback(root, scene_npz, broken_checkpoints, battery):
    # the whole command, as a user runs it (one subprocess: torch's import is ~3 s)
    battery.refused_in_subprocess("train", ["render", broken_checkpoints["truncated"], "--poses",
                                            scene_npz, "--out", root / "sub.npz", "--quiet"],
                                  "not a readable checkpoint")


def test_make_scene_refuses_a_read_only_folder(root, battery, capsys):
    folder = battery.read_only_folder(root / "read-only")  # skips as root, saying why
    try:
        battery.refused(capsys, lambda: main(["make-scene", str(folder / "scene.npz"), "--size",
                                              "8"]), str(folder), "Permission denied")
    finally:
        folder.chmod(0o700)


def test_a_whole_image_step_too_large_names_the_ways_to_a_smaller_one(scene_npz, battery, capsys,
                                                                     tmp_path, monkeypatch):
    # fern at 504×378 under the default (course) preset: 23 GiB a step of whole images; the
    # refusal said only "ask for less"
    monkeypatch.setattr("export.format.errors.available_memory", lambda: 1 << 20)
    for args, fixes in ((["--preset", "course"], ("--rays-per-batch", "--preset fast", "--size")),
                        (["--preset", "fast"], ("--rays-per-batch", "--samples"))):
        battery.refused(capsys, lambda: main(["scene", str(scene_npz), "--out",
                                              str(tmp_path / "run"), "--iterations", "1",
                                              *args]), "GiB", *fixes)
    assert not (tmp_path / "run").exists()

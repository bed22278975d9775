"""The bad-input battery of `nerf-view` (issue 15): its readers (model.onnx, the --poses file,
the --script file) fed zero-byte, truncated and wrong-type files, another project's ONNX,
missing keys, a newer format, NaN and infinities, non-rigid poses and count mismatches; its
writers (--out .png, .npz, .gif) given a folder, a path under a file and a full disk; a camera
on the scene centre; no display and no OpenGL 4.3. Each refusal: exit 2, one line naming the
file and the problem, no traceback, nothing left beside the output, an earlier output at the
same path untouched. Paths with spaces and non-ASCII characters must work.

main(argv) runs in-process (tests/conftest.py's `battery`); three cases run the command as a
subprocess: no traceback end to end, no display (DISPLAY unset) and no OpenGL 4.3 (Mesa told to
offer 3.3). Metadata values (n_samples 0, near > far, NaN intrinsics, ...) in both modes:
tests/viewer/test_robustness.py.
"""

import os
import shutil

import numpy as np
import pytest

from train.data import save_course_npz
from train.procedural import make_procedural_scene
from viewer.cli import main

BAD_FILES = ("zero-byte", "truncated", "wrong-type")


@pytest.fixture(scope="module")
def root(tmp_path_factory, battery):
    folder = tmp_path_factory.mktemp("bad-view") / battery.ODD_NAME
    folder.mkdir()
    return folder


@pytest.fixture(scope="module")
def model(root, analytic_models):
    return shutil.copy(analytic_models["scene"], root / "modèle.onnx")


@pytest.fixture(scope="module")
def poses(root):
    """A course-format poses file with images (4 views at 32 px, the ball model's size)."""
    path = root / "poses é.npz"
    save_course_npz(make_procedural_scene(size=32, views=4), path)
    return path


@pytest.fixture(scope="module")
def arrays(poses):
    with np.load(poses) as archive:
        return {key: archive[key] for key in archive.files}


def _headless(model, out, *extra):
    return lambda: main([str(model), "--headless", "--out", str(out), "--quiet", *map(str, extra)])


@pytest.fixture(scope="module")
def models(root, model, battery):
    files = battery.broken_files(model, root / "broken-models")
    files["foreign"] = battery.foreign_onnx(root / "other project.onnx")
    files["missing-keys"] = battery.scene_onnx(root / "missing.onnx", drop=("far", "intrinsics"))
    files["newer-format"] = battery.scene_onnx(root / "newer.onnx", nerf_onnx_format=99)
    return files


MODEL_CASES = {
    "zero-byte": "not a readable ONNX model", "truncated": "not a readable ONNX model",
    "wrong-type": "not a readable ONNX model", "foreign": "not a nerf-onnx model",
    "missing-keys": "lacks far, intrinsics", "newer-format": "nerf_onnx_format 99",
}


@pytest.mark.parametrize("case", sorted(MODEL_CASES))
@pytest.mark.parametrize("suffix", [".png", ".npz"])
def test_a_broken_model_is_refused_and_the_earlier_output_kept(root, models, poses, battery,
                                                              capsys, case, suffix):
    earlier = battery.Earlier(root / f"model-{case}" / f"out{suffix}")
    extra = ["--poses", poses] if suffix == ".npz" else []
    battery.refused(capsys, _headless(models[case], earlier.path, *extra), str(models[case]),
                    MODEL_CASES[case])
    earlier.untouched()


def _set(index, value):
    def change(array):
        array = array.astype(np.float32)
        array[index] = value
        return array
    return change


POSES_CASES = {  # changes to the good poses file's arrays -> words the error must hold
    "nan-pose": ({"poses": _set((1, 0, 3), np.nan)}, ["pose 1", "NaN"]),
    "inf-pose": ({"poses": _set((2, 1, 1), np.inf)}, ["pose 2", "NaN or infinite"]),
    "scaled-pose": ({"poses": lambda a: a * 2.0}, ["pose 0", "rigid"]),
    "sheared-pose": ({"poses": _set((3, 0, 1), 0.5)}, ["pose 3", "rigid"]),
    "nan-intrinsics": ({"intrinsics": _set((0, 2), np.nan)}, ["intrinsics", "finite"]),
    "negative-focal": ({"intrinsics": _set((1, 1), -5.0)}, ["intrinsics", "fx, fy > 0"]),
    "nan-image": ({"images": _set((0, 4, 4, 2), np.nan)}, ["'images'", "NaN"]),
    "inf-image": ({"images": _set((1, 4, 4, 2), np.inf)}, ["'images'", "NaN or infinite"]),
    "fewer-poses": ({"poses": lambda a: a[:-1]}, ["3 poses for 4 images"]),
    "no-poses": ({"poses": None}, ["no 'poses'"]),
    "poses-of-strings": ({"poses": lambda a: np.full(a.shape, "x")}, ["poses must be numbers"]),
}


@pytest.mark.parametrize("case", [*BAD_FILES, *sorted(POSES_CASES)])
def test_a_bad_poses_file_is_refused_before_the_model_loads(root, model, poses, arrays, battery,
                                                            capsys, case):
    if case in BAD_FILES:
        bad, words = battery.broken_files(poses, root / "broken-poses")[case], ["npz"]
    else:
        changes, words = POSES_CASES[case]
        data = {key: value.copy() for key, value in arrays.items()}
        for key, change in changes.items():
            if change is None:
                del data[key]
            else:
                data[key] = change(data[key])
        bad = root / "bad-poses" / f"{case}.npz"
        bad.parent.mkdir(exist_ok=True)
        np.savez(bad, **data)
    earlier = battery.Earlier(root / f"poses-{case}" / "renders.npz")
    battery.refused(capsys, _headless(model, earlier.path, "--poses", bad), str(bad), *words)
    earlier.untouched()


SCRIPT_CASES = {  # file content -> words the error must hold
    "zero-byte": (b"", "not JSON"),
    "truncated": (b'[{"drag": [0, 0, 10', "not JSON"),
    "wrong-type": (None, "not a text file"),  # a PNG
    "an-object": (b'{"key": "r"}', "JSON list of steps"),
    "drag-abc": (b'[{"drag": "abc"}]', "drag must be"),
    "resize-0": (b'[{"resize": [0, 0]}]', "resize must be"),
    "nan-sleep": (b'[{"sleep": NaN}]', "sleep must be"),
    "unknown-kind": (b'[{"jump": 1}]', "unknown kind 'jump'"),
    "unknown-key": (b'[{"key": "r", "speed": 2}]', "takes no 'speed'"),
}


@pytest.mark.parametrize("case", sorted(SCRIPT_CASES))
def test_a_bad_script_is_refused_before_any_window_opens(root, model, battery, capsys, case):
    content, words = SCRIPT_CASES[case]
    script = root / "scripts" / f"{case}.json"
    script.parent.mkdir(exist_ok=True)
    script.write_bytes(battery.png_bytes() if content is None else content)
    # no display is needed to be told: the script is read before the window is made
    battery.refused(capsys, lambda: main([str(model), "--script", str(script)]), str(script),
                    words)


SUFFIXES = (".gif", ".npz", ".png")


def _what(suffix, poses):
    """The options that make `suffix` the output: a frame, --poses renders, a turntable."""
    return {".png": [], ".npz": ["--poses", poses], ".gif": ["--turntable", "2"]}[suffix]


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_unwritable_outputs_are_refused_before_rendering(root, model, poses, battery, capsys,
                                                         suffix):
    extra = _what(suffix, poses)
    under = battery.under_a_file(root / f"under-a-file{suffix}", f"out{suffix}")
    battery.refused(capsys, _headless(model, under, *extra), str(under))
    if suffix != ".npz":  # --poses writes into a folder given as --out
        folder = root / f"folder{suffix}" / f"out{suffix}"
        folder.mkdir(parents=True)
        battery.refused(capsys, _headless(model, folder, *extra), str(folder), "is a folder")
    else:  # --poses into a folder that cannot be made
        folder = under.parent / "renders"
        battery.refused(capsys, _headless(model, folder, *extra), str(folder), "folder")


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_a_full_disk_is_one_line_and_keeps_the_earlier_output(root, model, poses, battery,
                                                              capsys, _gl_session, suffix):
    extra = _what(suffix, poses)
    with battery.full_disk(root / f"full-disk{suffix}", keep=(f"out{suffix}",)) as kept:
        earlier = kept[f"out{suffix}"]
        battery.refused(capsys, _headless(model, earlier.path, *extra, "--width", "64"),
                        f"out{suffix}", "cannot write")
        earlier.untouched()


def test_a_camera_on_the_scene_centre_is_refused(root, model, battery, capsys):
    earlier = battery.Earlier(root / "radius" / "frame.png")
    battery.refused(capsys, _headless(model, earlier.path, "--radius", "1e-30"), "--radius 1e-30",
                    "scene centre")
    earlier.untouched()


def test_odd_names_work(root, model, poses, _gl_session):
    frame, renders = root / "vue é ü.png", root / "rendus 日本.npz"
    assert main([str(model), "--headless", "--out", str(frame), "--quiet"]) == 0
    assert main([str(model), "--headless", "--poses", str(poses), "--out", str(renders),
                 "--quiet"]) == 0
    assert frame.stat().st_size > 0
    assert np.load(renders)["images"].shape == (4, 32, 32, 3)


def test_end_to_end_no_traceback_no_display_no_opengl_4_3(root, model, models, battery):
    battery.refused_in_subprocess("viewer", [models["truncated"], "--headless", "--out",
                                             root / "sub.png"], "not a readable ONNX model")
    battery.refused_in_subprocess("viewer", [model], "cannot open a window", "--headless",
                                  env={"DISPLAY": "", "WAYLAND_DISPLAY": ""})
    earlier = battery.Earlier(root / "no-gl" / "frame.png")
    battery.refused_in_subprocess("viewer", [model, "--headless", "--out", earlier.path],
                                  "OpenGL 4.3", env={"MESA_GL_VERSION_OVERRIDE": "3.3"})
    earlier.untouched()


def test_a_read_only_folder_is_refused_before_rendering(root, model, battery, capsys):
    folder = battery.read_only_folder(root / "read-only")  # skips as root, saying why
    try:
        battery.refused(capsys, _headless(model, folder / "frame.png"), str(folder),
                        "Permission denied")
    finally:
        folder.chmod(0o700)


def test_a_full_disk_under_a_poses_folder_leaves_it_as_it_was(root, model, poses, battery,
                                                              capsys, _gl_session):
    disk = root / "full-disk-folder"
    with battery.full_disk(disk, keep=("views/view_000.png",)) as kept:
        views, earlier = kept["views/view_000.png"].path.parent, kept["views/view_000.png"]
        before = sorted(os.listdir(disk))
        battery.refused(capsys, _headless(model, views, "--poses", poses, "--width", "64"),
                        "views", "cannot write")
        assert earlier.path.read_bytes() == battery.EARLIER
        assert os.listdir(views) == ["view_000.png"]  # no half-filled folder
        battery.refused(capsys, _headless(model, disk / "new", "--poses", poses, "--width",
                                          "64"), "new", "cannot write")
        assert sorted(os.listdir(disk)) == before  # no new folder, no temporary one


def test_moving_frames_with_more_samples_than_the_still_view_are_refused(model, battery,
                                                                         capsys, monkeypatch):
    """The window's moving frames take fewer samples a ray than its still view: more (the
    test model has 32) is refused before any window opens, naming both counts."""
    monkeypatch.delenv("DISPLAY", raising=False)  # refused before a display is looked for
    battery.refused(capsys, lambda: main([str(model), "--moving-samples", "64"]),
                    "--moving-samples 64", "32 samples a ray")
    battery.refused(capsys, lambda: main([str(model), "--samples", "16", "--moving-samples",
                                          "24"]), "--moving-samples 24", "16 samples a ray",
                    "--samples")

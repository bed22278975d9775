"""The bad-input battery of `nerf-export` (issue 15): its readers (checkpoint.pt, and model.onnx
for --mesh / --points) fed zero-byte, truncated and wrong-type files, other projects' files,
missing keys, newer formats and NaN weights; its writers (-o, --mesh, --points) given a folder,
a path under a file, a wrong suffix and a full disk. Each refusal: exit 2, one line naming the
file and the problem, no traceback, nothing left beside the output, an earlier output at the
same path untouched. Paths with spaces and non-ASCII characters must work.

main(argv) runs in-process (tests/conftest.py's `battery`); the ONNX inputs are analytic
(`battery.scene_onnx`), not exported (an export costs seconds; tests/export/test_cli.py
exports). Two cases run the command as a subprocess: no traceback end to end, and no OpenGL 4.3
(Mesa told to offer 3.3) for --points.
"""

import numpy as np
import pytest
import torch

from export.cli import main
from train.checkpoint import save_checkpoint
from train.models import NerfConfig, NerfMLP

RENDER_CONFIG = {
    "near": 0.5, "far": 2.5, "n_samples": 16, "height": 12, "width": 12,
    "intrinsics": [[15.0, 0.0, 6.0], [0.0, 15.0, 6.0], [0.0, 0.0, 1.0]],
    "poses": [[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -1.5], [0, 0, 0, 1.0]]],
}
BAD_FILES = ("zero-byte", "truncated", "wrong-type")


@pytest.fixture(scope="module")
def root(tmp_path_factory, battery):
    folder = tmp_path_factory.mktemp("bad-export") / battery.ODD_NAME
    folder.mkdir()
    return folder


@pytest.fixture(scope="module")
def checkpoints(root, battery):
    """A good scene checkpoint and broken ones: {case: path}."""
    torch.manual_seed(0)
    good = root / "good" / "checkpoint.pt"
    good.parent.mkdir()
    save_checkpoint(good, kind="nerf", iteration=1, render_config=RENDER_CONFIG,
                    model=NerfMLP(NerfConfig(width=16, color_width=8)))
    files = battery.broken_files(good, root / "broken", wrong=battery.npz_bytes())
    payload = torch.load(good, weights_only=True)
    nan_weights = {**payload, "state_dict": {k: v.clone() for k, v in
                                             payload["state_dict"].items()}}
    next(iter(nan_weights["state_dict"].values()))[0] = float("nan")
    for name, content in (
            ("a-list", [1, 2]), ("newer-format", {**payload, "format": 99}),
            ("unknown-kind", {**payload, "kind": "banana"}),
            ("no-camera", {**payload, "render_config": {"near": 0.5, "far": 2.5}}),
            ("near-beyond-far", {**payload, "render_config": {**RENDER_CONFIG, "near": 3.0}}),
            ("nan-intrinsics", {**payload, "render_config": {
                **RENDER_CONFIG, "intrinsics": [[np.nan, 0, 6], [0, 15, 6], [0, 0, 1]]}}),
            ("nan-weights", nan_weights),
            ("other-config", {**payload, "model_config": {"layers": 3}})):
        path = root / "broken" / name / "checkpoint.pt"
        path.parent.mkdir(parents=True)
        torch.save(content, path)
        files[name] = path
    files["good"] = good
    return files


CHECKPOINT_CASES = {
    "zero-byte": "not a readable checkpoint", "truncated": "not a readable checkpoint",
    "wrong-type": "not a readable checkpoint", "a-list": "not a nerf-onnx checkpoint",
    "newer-format": "format 99", "unknown-kind": "unknown model kind 'banana'",
    "no-camera": "render_config lacks", "near-beyond-far": "near", "nan-intrinsics": "intrinsics",
    "nan-weights": "NaN", "other-config": "unknown fields",
}


@pytest.mark.parametrize("case", sorted(CHECKPOINT_CASES))
@pytest.mark.parametrize("output", ["-o", "--mesh", "--points"])
def test_a_broken_checkpoint_is_refused_and_the_earlier_output_kept(root, checkpoints, battery,
                                                                   capsys, case, output):
    earlier = battery.Earlier(root / f"out-{case}{output}" / ("model.onnx" if output == "-o"
                                                              else "geometry.ply"))
    bad = checkpoints[case]
    battery.refused(capsys, lambda: main([str(bad), output, str(earlier.path)]), str(bad),
                    CHECKPOINT_CASES[case])
    earlier.untouched()
    assert sorted(p.name for p in bad.parent.iterdir()) == ["checkpoint.pt"]  # no model.onnx


@pytest.fixture(scope="module")
def models(root, battery):
    """ONNX inputs for --mesh / --points: a good analytic scene model and broken ones."""
    good = battery.scene_onnx(root / "modèle bon.onnx")
    files = battery.broken_files(good, root / "broken-onnx")
    files["foreign"] = battery.foreign_onnx(root / "other project.onnx")
    files["missing-keys"] = battery.scene_onnx(root / "missing.onnx", drop=("near", "poses"))
    files["newer-format"] = battery.scene_onnx(root / "newer.onnx", nerf_onnx_format=99)
    files["nan-intrinsics"] = battery.scene_onnx(
        root / "nan.onnx", intrinsics=[[float("nan"), 0, 6], [0, 15, 6], [0, 0, 1]])
    files["no-samples"] = battery.scene_onnx(root / "no-samples.onnx", n_samples=0)
    files["good"] = good
    return files


MODEL_CASES = {
    "zero-byte": "not a readable ONNX model", "truncated": "not a readable ONNX model",
    "wrong-type": "not a readable ONNX model", "foreign": "not a nerf-onnx model",
    "missing-keys": "lacks near, poses", "newer-format": "nerf_onnx_format 99",
    "nan-intrinsics": "'intrinsics'", "no-samples": "'n_samples'",
}


@pytest.mark.parametrize("case", sorted(MODEL_CASES))
@pytest.mark.parametrize("output", ["--mesh", "--points"])
def test_a_broken_onnx_is_refused_and_the_earlier_output_kept(root, models, battery, capsys,
                                                             case, output):
    earlier = battery.Earlier(root / f"onnx-{case}{output}" / "geometry.ply")
    bad = models[case]
    battery.refused(capsys, lambda: main([str(bad), output, str(earlier.path)]), str(bad),
                    MODEL_CASES[case])
    earlier.untouched()


@pytest.mark.parametrize("output", ["-o", "--mesh", "--points"])
def test_unwritable_outputs_are_refused_before_any_work(root, checkpoints, models, battery,
                                                        capsys, output):
    source = checkpoints["good"] if output == "-o" else models["good"]
    name = "model.onnx" if output == "-o" else "geometry.ply"
    under = battery.under_a_file(root / f"under-a-file{output}", name)
    battery.refused(capsys, lambda: main([str(source), output, str(under)]), str(under),
                    "is a file")
    folder = root / f"folder{output}" / name
    folder.mkdir(parents=True)
    battery.refused(capsys, lambda: main([str(source), output, str(folder)]), str(folder),
                    "is a folder")
    if output != "-o":
        wrong = root / "geometry.stl"
        battery.refused(capsys, lambda: main([str(source), output, str(wrong)]), str(wrong),
                        ".stl")
    assert sorted(p.name for p in checkpoints["good"].parent.iterdir()) == ["checkpoint.pt"]


@pytest.mark.parametrize("output", ["--mesh", "--points"])
def test_a_full_disk_is_one_line_and_keeps_the_earlier_output(root, models, battery, capsys,
                                                              output):
    with battery.full_disk(root / f"full-disk{output}", keep=("geometry.ply",)) as kept:
        earlier = kept["geometry.ply"]
        battery.refused(capsys, lambda: main([str(models["good"]), output, str(earlier.path),
                                              "--resolution", "24", "--threshold", "1"]),
                        "geometry.ply", "cannot write")
        earlier.untouched()


def test_mesh_and_points_work_under_odd_names(root, models):
    mesh_path, points_path = root / "maillage é.ply", root / "points ü.ply"
    assert main([str(models["good"]), "--mesh", str(mesh_path), "--resolution", "16",
                 "--threshold", "1"]) == 0
    assert main([str(models["good"]), "--points", str(points_path)]) == 0
    assert mesh_path.stat().st_size > 0 and points_path.stat().st_size > 0


def test_end_to_end_no_traceback_and_no_opengl_4_3(root, checkpoints, models, battery):
    battery.refused_in_subprocess("export", [checkpoints["truncated"], "-o", root / "sub.onnx"],
                                  "not a readable checkpoint")
    # Mesa offers only OpenGL 3.3: --points needs 4.3's compute shaders
    earlier = battery.Earlier(root / "no-gl" / "points.ply")
    battery.refused_in_subprocess("export", [models["good"], "--points", earlier.path],
                                  "OpenGL 4.3", env={"MESA_GL_VERSION_OVERRIDE": "3.3"})
    earlier.untouched()


def test_a_read_only_folder_is_refused_before_any_work(root, models, battery, capsys):
    folder = battery.read_only_folder(root / "read-only")  # skips as root, saying why
    try:
        battery.refused(capsys, lambda: main([str(models["good"]), "--mesh",
                                              str(folder / "m.ply")]), str(folder),
                        "Permission denied")
    finally:
        folder.chmod(0o700)

"""export/cli.py: `nerf-export` writes the file, checks parity, turns bad input into one line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from export import cli, onnx_export, parity
from export.format import runtime
from train.checkpoint import save_checkpoint
from train.models import ImageMLP, ImageMLPConfig, NerfConfig, NerfMLP

ROOT = Path(__file__).resolve().parents[2]
RENDER_CONFIG = {
    "near": 0.5, "far": 2.5, "n_samples": 16, "height": 12, "width": 12,
    "intrinsics": [[15.0, 0.0, 6.0], [0.0, 15.0, 6.0], [0.0, 0.0, 1.0]],
    "poses": [[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -1.5], [0, 0, 0, 1.0]]],
}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("checkpoints")
    torch.manual_seed(0)
    save_checkpoint(folder / "scene.pt", kind="nerf", iteration=1, render_config=RENDER_CONFIG,
                    model=NerfMLP(NerfConfig(width=32, color_width=16)))
    save_checkpoint(folder / "image.pt", kind="image", iteration=1,
                    render_config={"image_size": [8, 8]}, model=ImageMLP(ImageMLPConfig(4, 16)))
    save_checkpoint(folder / "no_camera.pt", kind="nerf", iteration=1,
                    render_config={"near": 0.5, "far": 2.5},
                    model=NerfMLP(NerfConfig(width=8, depth=2, skip=1, color_width=8)))
    torch.save({"kind": "banana", "state_dict": {}}, folder / "banana.pt")
    (folder / "corrupt.pt").write_bytes(b"PK\x03\x04 this is no checkpoint" * 20)
    return {path.stem: path for path in folder.iterdir()}


def copy_to(source: Path, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / source.name
    target.write_bytes(source.read_bytes())
    return target


def test_default_output_is_model_onnx_next_to_the_checkpoint(checkpoints, tmp_path):
    """A real `python -m export` process: only our lines on stdout, nothing on stderr
    (the dynamo exporter's progress lines, warnings and log records are silenced)."""
    checkpoint = copy_to(checkpoints["image"], tmp_path / "run")
    result = subprocess.run([sys.executable, "-m", "export", str(checkpoint)],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    assert result.stdout.startswith(f"wrote {tmp_path / 'run' / 'model.onnx'} (")
    assert len(result.stdout.splitlines()) == 1
    assert runtime.read_metadata(tmp_path / "run" / "model.onnx")["kind"] == "image"


@pytest.mark.parametrize("name", ["scene", "image"])
def test_check_prints_a_parity_table_and_passes(checkpoints, tmp_path, capsys, name):
    out_path = tmp_path / "m.onnx"
    argv = [str(checkpoints[name]), "-o", str(out_path), "--check", "--chunk", "1000"]
    assert cli.main(argv) == 0
    out, err = capsys.readouterr()
    assert "onnx.checker: ok" in out and out.rstrip().endswith("parity: ok")
    rows = [line for line in out.splitlines() if line.startswith("| ") and "---" not in line][1:]
    outputs = ["rgb", "sigma"] if name == "scene" else ["rgb"]
    assert len(rows) == 2 * len(outputs)  # random inputs + real inputs (pose 0 rays / pixels)
    assert [row.split(" | ")[2] for row in rows] == outputs * 2
    assert all(" | yes | " in row for row in rows)
    if name == "scene":
        assert "pose 0 rays (144 × 16)" in out


def test_check_fails_with_exit_1_above_tolerance(checkpoints, tmp_path, capsys, monkeypatch):
    real = parity.onnx_outputs

    def off_by_1e4(*args, **kwargs):
        outputs = real(*args, **kwargs)
        outputs["sigma"] = outputs["sigma"] + 1e-4
        return outputs

    monkeypatch.setattr(parity, "onnx_outputs", off_by_1e4)
    assert cli.main([str(checkpoints["scene"]), "-o", str(tmp_path / "m.onnx"), "--check"]) == 1
    out, _ = capsys.readouterr()
    assert "| sigma | 1.00e-04 | NO |" in out and "| rgb |" in out and "note:" not in out
    assert out.rstrip().endswith("parity: FAILED")


def test_check_reports_an_unstable_torch_reference(checkpoints, tmp_path, capsys, monkeypatch):
    real, calls = parity.torch_outputs, []

    def first_call_off(*args, **kwargs):  # check_parity calls torch twice per input set
        outputs = real(*args, **kwargs)
        calls.append(1)
        if len(calls) % 2 == 1:
            outputs["sigma"] = outputs["sigma"] + 1e-3
        return outputs

    monkeypatch.setattr(parity, "torch_outputs", first_call_off)
    assert cli.main([str(checkpoints["scene"]), "-o", str(tmp_path / "m.onnx"), "--check"]) == 0
    out, _ = capsys.readouterr()
    assert "| sigma | " in out and "| yes | 1.0e-03 |" in out
    assert "note: torch's own output changed by 1.0e-03" in out


def assert_refused(capsys, argv, fragment, leftover_dir=None):
    """Exit 2, exactly one stderr line naming the problem, no traceback, no file left."""
    assert cli.main([str(a) for a in argv]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert len(err.splitlines()) == 1, err
    assert "error: " in err and fragment in err, err
    assert "Traceback" not in err
    if leftover_dir is not None:
        assert list(Path(leftover_dir).iterdir()) == []


def test_missing_checkpoint(tmp_path, capsys):
    assert_refused(capsys, [tmp_path / "absent.pt", "-o", tmp_path / "out" / "m.onnx"],
                   "absent.pt: no such checkpoint file")


def test_corrupt_checkpoint(checkpoints, tmp_path, capsys):
    assert_refused(capsys, [checkpoints["corrupt"], "-o", tmp_path / "m.onnx"],
                   "not a readable checkpoint", leftover_dir=tmp_path)


def test_unknown_kind(checkpoints, tmp_path, capsys):
    assert_refused(capsys, [checkpoints["banana"], "-o", tmp_path / "m.onnx"],
                   "unknown model kind 'banana'", leftover_dir=tmp_path)


def test_scene_checkpoint_without_camera(checkpoints, tmp_path, capsys):
    assert_refused(capsys, [checkpoints["no_camera"], "-o", tmp_path / "m.onnx"],
                   "render_config lacks height, width, intrinsics, poses", leftover_dir=tmp_path)


def test_output_folder_does_not_exist(checkpoints, capsys):
    assert_refused(capsys, [checkpoints["image"], "-o", "/nonexistent/dir/x.onnx"],
                   "output folder /nonexistent/dir does not exist")


def test_output_parent_is_a_file(checkpoints, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert_refused(capsys, [checkpoints["image"], "-o", tmp_path / "file" / "x.onnx"],
                   "cannot write here")
    assert [p.name for p in tmp_path.iterdir()] == ["file"]


def test_output_is_a_folder(checkpoints, tmp_path, capsys):
    assert_refused(capsys, [checkpoints["image"], "-o", tmp_path], "is a folder",
                   leftover_dir=tmp_path)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders anyway")
def test_read_only_output_folder(checkpoints, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    try:
        assert_refused(capsys, [checkpoints["image"], "-o", locked / "m.onnx"],
                       "cannot write here", leftover_dir=locked)
    finally:
        locked.chmod(0o700)


def test_unwritable_output_folder(checkpoints, tmp_path, capsys, monkeypatch):
    # the read-only case as root sees it: the temporary file beside the output cannot be made
    import export.format.errors

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(export.format.errors.tempfile, "mkstemp", refuse)
    assert_refused(capsys, [checkpoints["image"], "-o", tmp_path / "m.onnx"],
                   "cannot write here (Permission denied)", leftover_dir=tmp_path)


@pytest.mark.parametrize("module", ["onnxscript", "onnx"])
def test_missing_exporter_dependency(checkpoints, tmp_path, capsys, monkeypatch, module):
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now raises ImportError
    assert_refused(capsys, [checkpoints["image"], "-o", tmp_path / "m.onnx"],
                   "ONNX export needs onnx and onnxscript: pip install onnx onnxscript",
                   leftover_dir=tmp_path)


def test_unreachable_opset(checkpoints, tmp_path, capsys):
    assert_refused(capsys, [checkpoints["image"], "-o", tmp_path / "m.onnx", "--opset", "30"],
                   "cannot export at opset 30", leftover_dir=tmp_path)


def test_bad_option_values_are_usage_errors(checkpoints, capsys):
    for argv, message in ((["--chunk", "0"], "argument --chunk: must be >= 1, got 0"),
                          (["--opset", "x"], "argument --opset: must be an integer, got 'x'")):
        with pytest.raises(SystemExit) as exit_info:
            cli.main([str(checkpoints["image"]), *argv])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1


def test_python_dash_m_export(checkpoints, tmp_path):
    """The real process: `python -m export` exits 2 with one line and no traceback."""
    result = subprocess.run([sys.executable, "-m", "export", str(tmp_path / "absent.pt")],
                            capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "no such checkpoint file" in result.stderr
    assert "Traceback" not in result.stderr
    help_text = subprocess.run([sys.executable, "-m", "export", "--help"], capture_output=True,
                               text=True, cwd=ROOT)
    assert help_text.returncode == 0 and "--check" in help_text.stdout


def test_export_is_repeatable(checkpoints, tmp_path):
    """Same checkpoint, same bytes: re-exporting does not churn the file."""
    first = onnx_export.export_checkpoint(checkpoints["image"], tmp_path / "a.onnx")
    second = onnx_export.export_checkpoint(checkpoints["image"], tmp_path / "b.onnx")
    assert first.read_bytes() == second.read_bytes()
    assert np.isfinite(runtime.open_model(first).run_coords(np.zeros((1, 2)))).all()


@pytest.mark.parametrize("extra", [["--check"], ["--points", "p.ply"]])
def test_a_bad_provider_is_refused_before_anything_is_exported(checkpoints, tmp_path, capsys,
                                                                extra):
    extra = [str(tmp_path / e) if e.endswith(".ply") else e for e in extra]
    assert_refused(capsys, [checkpoints["scene"], "-o", tmp_path / "m.onnx", "--provider",
                            "bogus", *extra], "unknown provider 'bogus'", leftover_dir=tmp_path)


def test_without_torch_an_export_says_in_one_line_to_install_the_training_extra(
        checkpoints, env_without, tmp_path):
    """The viewer's plain install (`pip install .`) has no torch: exporting a checkpoint is one
    line naming the missing module and the extra, exit 2, nothing written; --help works."""
    env = env_without("torch", "onnxscript", "matplotlib", "skimage")
    out = tmp_path / "out"
    out.mkdir()
    result = subprocess.run([sys.executable, "-m", "export", str(checkpoints["image"]), "-o",
                             str(out / "m.onnx")], capture_output=True, text=True,
                            cwd=ROOT, env=env)
    assert result.returncode == 2, result.stderr
    assert result.stdout == "" and result.stderr.count("\n") == 1, result.stderr
    assert result.stderr.startswith("nerf-export: error: torch is not installed")
    assert 'pip install "nerf-onnx[train]"' in result.stderr
    assert list(out.iterdir()) == []
    help_text = subprocess.run([sys.executable, "-m", "export", "--help"], capture_output=True,
                               text=True, cwd=ROOT, env=env)
    assert help_text.returncode == 0 and "--mesh" in help_text.stdout, help_text.stderr

"""nerf-view's command line: help, option checks, and the input errors that need no exported
model (exit code 2, one line on stderr, no traceback). Model-dependent cases are in
test_headless.py (poses, GL) and test_app.py (no display)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import onnx
import pytest
from onnx import TensorProto, helper

from viewer import cli

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _prog(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["nerf-view"])  # what cli_entry names in error lines


def run(argv) -> int:
    return cli.main([str(a) for a in argv])


def assert_one_line(capsys, fragment: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("nerf-view: error: "), err
    assert fragment in err, err
    return err


def test_help_lists_the_modes_and_controls(capsys):
    with pytest.raises(SystemExit) as exit_info:
        run(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for fragment in ("--headless", "--poses", "--turntable", "--script", "left-drag rotate",
                     "S screenshot"):
        assert fragment in out


def test_help_says_where_w_writes_and_what_a_camera_path_sets(capsys, monkeypatch):
    monkeypatch.setattr(cli, "NGP_OFFSET", (1.0, 2.0, 3.0))  # the default shown is the constant
    with pytest.raises(SystemExit):
        run(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "W writes the camera path" in out
    assert "a nerfstudio camera path: its render_width" in out
    assert "a nerfstudio camera path: its render_height" in out
    assert "(default 1 2 3, instant-ngp's)" in out


@pytest.mark.parametrize("argv, fragment", [
    (["m.onnx", "--out", "a.png"], "--out needs --headless"),
    (["m.onnx", "--turntable", "4"], "--turntable needs --headless"),
    (["m.onnx", "--headless"], "--headless needs --out"),
    (["m.onnx", "--headless", "--out", "a.txt"], "--out must be an image file"),
    (["m.onnx", "--headless", "--turntable", "4", "--out", "a.png"], "must end in .gif or .mp4"),
    (["m.onnx", "--headless", "--poses", "p.npz", "--out", "a.png"], "a .npz file or a folder"),
    (["m.onnx", "--headless", "--poses", "p.npz", "--turntable", "3", "--out", "a.gif"],
     "cannot be combined"),
    (["m.onnx", "--headless", "--out", "a.png", "--script", "s.json"], "apply to the window"),
    (["m.onnx", "--headless", "--out", "a.png", "--moving-samples", "8"], "apply to the window"),
    (["m.onnx", "--moving-samples", "0"], "argument --moving-samples: must be >= 1, got 0"),
    (["m.onnx", "--width", "0"], "argument --width: must be >= 1, got 0"),
    (["m.onnx", "--turntable", "many"], "argument --turntable: must be an integer"),
    (["m.onnx", "--azimuth", "nan"], "argument --azimuth: must be finite"),
    (["m.onnx", "--bake-threshold", "0"], "argument --bake-threshold: must be > 0"),
])
def test_impossible_options_are_one_line_usage_errors(capsys, argv, fragment):
    with pytest.raises(SystemExit) as exit_info:
        run(argv)
    assert exit_info.value.code == 2
    assert fragment in capsys.readouterr().err


def test_missing_model(tmp_path, capsys):
    assert run([tmp_path / "nope.onnx", "--headless", "--out", tmp_path / "a.png"]) == 2
    assert_one_line(capsys, "no such model file")


def test_a_file_that_is_not_onnx(tmp_path, capsys):
    bad = tmp_path / "model.onnx"
    bad.write_bytes(b"\x00garbage")
    assert run([bad, "--headless", "--out", tmp_path / "a.png"]) == 2
    assert_one_line(capsys, "not a readable ONNX model")


def test_an_onnx_file_that_is_not_nerf_onnx(tmp_path, capsys):
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "plain",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    path = tmp_path / "plain.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    assert run([path, "--headless", "--out", tmp_path / "a.png"]) == 2
    assert_one_line(capsys, "not a nerf-onnx model")
    assert not (tmp_path / "a.png").exists()


def test_missing_poses_file_fails_before_the_model_is_opened(tmp_path, capsys):
    # the model does not exist either: the poses file is checked first (it is cheaper)
    assert run([tmp_path / "m.onnx", "--headless", "--poses", tmp_path / "p.npz",
                "--out", tmp_path / "o.npz"]) == 2
    assert_one_line(capsys, "p.npz: no such file")


def test_python_dash_m_viewer_prints_one_line_without_traceback(tmp_path):
    result = subprocess.run([sys.executable, "-m", "viewer", str(tmp_path / "nope.onnx")],
                            capture_output=True, text=True, cwd=REPO, timeout=60)
    assert result.returncode == 2
    assert result.stderr.startswith("nerf-view: error: ") and result.stderr.count("\n") == 1
    assert "Traceback" not in result.stderr


def test_whole_viewer_package_imports_without_torch():
    # the viewer must run where torch is not installed: block it, import every module of the
    # package (the core ones and everything this issue added), and check nothing pulled it in
    code = ("import importlib, pkgutil, sys\n"
            "sys.modules['torch'] = None\n"
            "import viewer\n"
            "names = [m.name for m in pkgutil.iter_modules(viewer.__path__)\n"
            "         if m.name != '__main__']\n"
            "for name in names:\n"
            "    importlib.import_module('viewer.' + name)\n"
            "import viewer.app, viewer.headless, viewer.image_view, viewer.pipeline, viewer.cli\n"
            "assert 'train' not in sys.modules, 'viewer imported train/'\n"
            "print(len(names))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            cwd=REPO, timeout=60)
    assert result.returncode == 0, result.stderr
    assert int(result.stdout) >= 10  # camera, rays, gl, compositor, display + this five

"""The viewer runs without torch: in a fresh process, open a model, render a frame headless and
run the window's set-up, then check that neither torch nor the project's torch side (train/,
export.onnx_export) was ever imported. By behaviour, not by grepping imports: whatever path the
imports take (a helper in export.format, a re-export, a function-level import), it counts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TORCH_SIDE = ("torch", "train", "export.onnx_export")

CHILD = f"""
import sys
from export.format.runtime import open_model
from viewer import cli
from viewer.app import AppOptions, scene_setup

model_path, out = sys.argv[1], sys.argv[2]
# a frame, headless, through the command line
assert cli.main([model_path, "--headless", "--out", out, "--width", "16", "--quiet"]) == 0
# what the window runs before its first frame (its pipeline, with the bake, and its camera),
# then one frame's CPU half as the window's worker produces it
pipeline, camera = scene_setup(open_model(model_path), AppOptions())
blocks = list(pipeline.blocks(camera.pose(), 8, 8))
assert sum(block.n_rays for block in blocks) == 64
print("loaded:", [name for name in {TORCH_SIDE!r} if name in sys.modules])
"""


def test_headless_frame_and_window_set_up_never_import_torch(analytic_models, _gl_session,
                                                             env_without, tmp_path):
    # _gl_session: skips (with the reason) where no OpenGL 4.3 context can be made; the child
    # runs as in the plain install (`pip install .`): the [train] extra's modules do not import
    out = tmp_path / "frame.png"
    result = subprocess.run([sys.executable, "-c", CHILD, str(analytic_models["scene"]), str(out)],
                            capture_output=True, text=True, cwd=REPO, timeout=300,
                            env=env_without("torch", "onnxscript", "matplotlib", "skimage"))
    assert result.returncode == 0, result.stderr
    assert out.is_file()
    assert "loaded: []" in result.stdout, result.stdout

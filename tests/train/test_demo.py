"""`make demo`'s job end to end, shortened: train (fast preset) -> export -> headless turntable."""

import numpy as np
from PIL import Image

from train.checkpoint import load_checkpoint
from train.demo import DEMO_LR, DEMO_LR_DECAY, DEMO_LR_WARMUP, DEMO_NETWORK_LR, run_demo


def test_demo_trains_exports_and_writes_a_turntable(tmp_path, capsys):
    out = tmp_path / "demo"
    assert run_demo(out, seconds=3.0, size=24, window=False, frames=3) == 0
    for name in ("checkpoint.pt", "model.onnx", "metrics.json", "test_view.png", "orbit.gif"):
        assert (out / name).is_file(), name
    with Image.open(out / "orbit.gif") as gif:
        assert gif.n_frames == 3
        assert np.asarray(gif.convert("L")).std() > 1.0  # not a blank frame
    said = capsys.readouterr().out
    assert "held-out PSNR" in said and str(out / "orbit.gif") in said
    # the fast preset, but a 2-minute budget is too short to anneal its learning rate
    config = load_checkpoint(out / "checkpoint.pt")["render_config"]["train_config"]
    assert config["lr_decay"] == DEMO_LR_DECAY == 1.0
    assert config["lr"] == DEMO_LR == 1e-2 and config["lr_warmup"] == DEMO_LR_WARMUP == 0
    assert config["network_lr"] is DEMO_NETWORK_LR is None  # the grids' rate for the MLPs too
    assert config["name"] == "fast"

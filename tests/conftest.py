"""Fixtures shared by every test package, and the helpers of the bad-input batteries
(tests/*/test_bad_input.py, issue 15)."""

import contextlib
import io
import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from PIL import Image

from export.format.metadata import build_metadata

REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def shared_data() -> Path:
    """The development data folder ../shared/data (see its README); skips when absent."""
    folder = (REPO_ROOT / ".." / "shared" / "data").resolve()
    if not folder.is_dir():
        pytest.skip("shared data folder ../shared/data not found")
    return folder


# --- the bad-input batteries (tests/*/test_bad_input.py, issue 15) ------------------------------

ODD_NAME = "a folder with spaces é ü 日本"
"""A path part with spaces and non-ASCII characters: every command must work under it."""

EARLIER = b"an earlier output, which a refused command must leave as it is\n"


def refused(capsys, call, *words: str) -> str:
    """call() (a CLI main, in-process) exits 2 with ONE line on stderr holding every word and no
    traceback anywhere (argparse's SystemExit counts as an exit); returns that line."""
    try:
        code = call()
    except SystemExit as stop:
        code = stop.code
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "Traceback" not in captured.err + captured.out, captured.err
    assert code == 2, (code, err)
    assert len(err.splitlines()) == 1, err
    for word in words:
        assert word in err, (word, err)
    return err


def refused_in_subprocess(module: str, argv: list, *words: str, env: dict | None = None) -> str:
    """`python -m module argv`: end to end, exit 2, one line on stderr, no traceback."""
    run = subprocess.run([sys.executable, "-m", module, *map(str, argv)], capture_output=True,
                         text=True, cwd=REPO_ROOT, env={**os.environ, **(env or {})},
                         timeout=120)
    err = run.stderr.strip()
    assert "Traceback" not in run.stderr + run.stdout, run.stderr
    assert run.returncode == 2, (run.returncode, err)
    assert len(err.splitlines()) == 1, err
    for word in words:
        assert word in err, (word, err)
    return err


class Earlier:
    """An earlier output at `path`, written now; `untouched()` checks, after a refused command,
    that its bytes are the same and that nothing else (no temporary) appeared in its folder."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_bytes(EARLIER)
        self.listing = sorted(os.listdir(self.path.parent))

    def untouched(self) -> None:
        assert self.path.read_bytes() == EARLIER, f"{self.path} was changed"
        assert sorted(os.listdir(self.path.parent)) == self.listing, "something was left behind"


def png_bytes(mode: str = "RGB", size: int = 4) -> bytes:
    """A small valid PNG (any Pillow mode) as bytes: the wrong type for every other reader."""
    buffer = io.BytesIO()
    Image.new(mode, (size, size)).save(buffer, format="PNG")
    return buffer.getvalue()


def npz_bytes(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **(arrays or {"x": np.zeros(3)}))
    return buffer.getvalue()


def broken_files(good: Path, folder: Path, wrong: bytes | None = None) -> dict[str, Path]:
    """Broken copies of the file `good`, with its name, each in its own sub-folder of
    `folder`: zero-byte, truncated (its first half) and wrong-type (another format's bytes:
    `wrong`, by default a PNG, or an npz where `good` is an image)."""
    data = good.read_bytes()
    if wrong is None:
        wrong = npz_bytes() if good.suffix.lower() in (".png", ".jpg", ".jpeg") else png_bytes()
    out = {}
    for name, content in (("zero-byte", b""), ("truncated", data[:len(data) // 2]),
                          ("wrong-type", wrong)):
        path = folder / name / good.name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content)
        out[name] = path
    return out


def under_a_file(folder: Path, name: str) -> Path:
    """An output path whose folder is a regular file: unwritable even for root (chmod is not)."""
    folder.mkdir(parents=True, exist_ok=True)
    blocker = folder / "a-regular-file"
    blocker.write_bytes(b"not a folder\n")
    return blocker / name


def read_only_folder(folder: Path) -> Path:
    """A folder with mode 0o500; skips (with the reason) where that stops no write: as root."""
    if os.geteuid() == 0:
        pytest.skip("running as root, where mode 0o500 does not stop writes (the case of a "
                    "path under a regular file covers an unwritable folder)")
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o500)
    return folder


@contextlib.contextmanager
def full_disk(folder: Path, keep: tuple[str, ...] = ()):
    """Yield `folder` on a full file system: a 1 MiB tmpfs (root) filled up, with the names in
    `keep` written there first as `Earlier` outputs (yielded as a dict). Not root: the same
    folder on the ordinary disk with RLIMIT_FSIZE at 1 byte while the block runs (Python ignores
    SIGXFSZ, so a larger write fails with EFBIG, as a full disk fails with ENOSPC). Skips, with
    the reason, where neither can be made."""
    folder.mkdir(parents=True, exist_ok=True)
    mounted = False
    if os.geteuid() == 0:
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(folder)],
                                 capture_output=True).returncode == 0
    try:
        earlier = {name: Earlier(folder / name) for name in keep}
        if mounted:
            with contextlib.suppress(OSError), open(folder / ".filler", "wb") as filler:
                while True:
                    filler.write(b"\0" * 65536)
                    filler.flush()
            for entry in earlier.values():
                entry.listing = sorted(os.listdir(folder))
            yield earlier
            return
        try:
            soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
            resource.setrlimit(resource.RLIMIT_FSIZE, (1, hard))
        except (ValueError, OSError) as error:
            pytest.skip(f"cannot make a full disk: no tmpfs mount and no RLIMIT_FSIZE ({error})")
        try:
            yield earlier
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def scene_onnx(path: Path, drop: tuple[str, ...] = (), **changes) -> Path:
    """A tiny nerf-onnx scene model written with onnx.helper (no export's seconds): a ball of
    density 40·(0.5 − |p|) at the origin, colour sigmoid(p + d), seen by one camera at z = −2.
    drop / changes: metadata keys to leave out / to set (a broken or newer file)."""
    float_rows = [helper.make_tensor_value_info(name, TensorProto.FLOAT, ["n", 3])
                  for name in ("points", "directions")]
    constants = [numpy_helper.from_array(np.asarray(v, np.float32 if k != "axes" else np.int64), k)
                 for k, v in (("axes", [1]), ("radius", [0.5]), ("density", [40.0]))]
    nodes = [helper.make_node("Mul", ["points", "points"], ["squares"]),
             helper.make_node("ReduceSum", ["squares", "axes"], ["distance2"], keepdims=1),
             helper.make_node("Sqrt", ["distance2"], ["distance"]),
             helper.make_node("Sub", ["radius", "distance"], ["inside"]),
             helper.make_node("Mul", ["inside", "density"], ["sigma"]),
             helper.make_node("Add", ["points", "directions"], ["logits"]),
             helper.make_node("Sigmoid", ["logits"], ["rgb"])]
    graph = helper.make_graph(
        nodes, "ball", float_rows,
        [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, ["n", 3]),
         helper.make_tensor_value_info("sigma", TensorProto.FLOAT, ["n", 1])], constants)
    pose = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -2.0], [0, 0, 0, 1.0]]
    render_config = {"near": 1.0, "far": 3.0, "n_samples": 16, "height": 12, "width": 12,
                     "intrinsics": [[15.0, 0, 5.5], [0, 15.0, 5.5], [0, 0, 1.0]],
                     "poses": [pose], "background": [0.0, 0.0, 0.0]}
    metadata = {**build_metadata("nerf", {"pos_frequencies": 0, "dir_frequencies": 0},
                                 render_config, {}, opset=17), **changes}
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for key, value in metadata.items():
        if key not in drop:
            entry = model.metadata_props.add()
            entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, path)
    return path


def foreign_onnx(path: Path) -> Path:
    """An ONNX file of another project: a plain MLP (features -> logits), no nerf-onnx
    metadata."""
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["features", "W"], ["hidden"]),
         helper.make_node("Relu", ["hidden"], ["logits"])], "mlp",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", 4])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", 2])],
        [numpy_helper.from_array(np.ones((4, 2), np.float32), "W")])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    return path


class Battery:
    """The helpers above, for the test modules (--import-mode=importlib: a conftest cannot be
    imported by name, so they come as the `battery` fixture)."""

    ODD_NAME = ODD_NAME
    EARLIER = EARLIER
    refused = staticmethod(refused)
    refused_in_subprocess = staticmethod(refused_in_subprocess)
    Earlier = Earlier
    png_bytes = staticmethod(png_bytes)
    npz_bytes = staticmethod(npz_bytes)
    broken_files = staticmethod(broken_files)
    under_a_file = staticmethod(under_a_file)
    read_only_folder = staticmethod(read_only_folder)
    full_disk = staticmethod(full_disk)
    scene_onnx = staticmethod(scene_onnx)
    foreign_onnx = staticmethod(foreign_onnx)


@pytest.fixture(scope="session")
def battery() -> type[Battery]:
    """The bad-input batteries' helpers (`Battery`)."""
    return Battery


BLOCKER = """import sys


class _NotInstalled:
    \"\"\"Meta-path finder: these modules (and their submodules) are not installed.\"\"\"

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {modules!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None


sys.meta_path.insert(0, _NotInstalled())
"""


@pytest.fixture
def env_without(tmp_path):
    """env_without("torch", ...): os.environ for a subprocess in which those modules cannot be
    imported, as in an install without the [train] extra (pyproject.toml): PYTHONPATH leads to
    a sitecustomize.py whose meta-path finder raises ModuleNotFoundError for them."""

    def make(*modules: str) -> dict[str, str]:
        folder = tmp_path / "not_installed"
        folder.mkdir(exist_ok=True)
        (folder / "sitecustomize.py").write_text(BLOCKER.format(modules=set(modules)))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(folder),
                                                          env.get("PYTHONPATH"))))
        return env

    return make

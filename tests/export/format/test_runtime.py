"""export/runtime.py: torch-free opening, validation and chunked running of nerf-onnx files."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from export import onnx_export
from export.format import metadata, runtime
from export.format.errors import UserError
from train.checkpoint import MODEL_KINDS
from train.models import ImageMLP, ImageMLPConfig, NerfConfig, NerfMLP

RENDER_CONFIG = {
    "near": 0.5, "far": 2.5, "n_samples": 16, "height": 8, "width": 8,
    "intrinsics": [[10.0, 0.0, 4.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]],
    "poses": [[[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -1.5], [0, 0, 0, 1.0]]],
}


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    torch.manual_seed(0)
    model = NerfMLP(NerfConfig(width=16, depth=3, skip=1, color_width=8))
    return onnx_export.export_model(model, "nerf", RENDER_CONFIG, {"test_psnr": 20.0},
                                    tmp_path_factory.mktemp("scene") / "scene.onnx")


@pytest.fixture(scope="module")
def image_file(tmp_path_factory):
    torch.manual_seed(0)
    return onnx_export.export_model(ImageMLP(ImageMLPConfig(2, 8)), "image",
                                    {"image_size": [6, 10]}, {"psnr": 30.0},
                                    tmp_path_factory.mktemp("image") / "image.onnx")


def with_metadata(source, target, change: dict, drop: tuple = (), raw: dict | None = None):
    """Copy an ONNX file, overriding (`change`: JSON-encoded, `raw`: as text) or dropping
    metadata entries."""
    proto = onnx.load(source)
    props = {p.key: p.value for p in proto.metadata_props}
    props.update({k: json.dumps(v) for k, v in change.items()})
    props.update(raw or {})
    for key in drop:
        props.pop(key)
    onnx.helper.set_model_props(proto, props)
    onnx.save(proto, target)
    return target


def one_line_error(call, path, fragment: str) -> str:
    with pytest.raises(UserError) as error:
        call(path)
    message = str(error.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert fragment in message
    return message


def test_importing_and_running_does_not_import_torch(scene_file, image_file):
    script = textwrap.dedent(f"""
        import sys
        import numpy as np
        from export.format import runtime
        model = runtime.open_model({str(scene_file)!r})
        rgb, sigma = model.run(np.ones((5, 3)), np.ones((5, 3)), chunk=2)
        runtime.open_model({str(image_file)!r}).run_coords(np.zeros((2, 2)))
        runtime.read_metadata({str(scene_file)!r})
        assert rgb.shape == (5, 3) and sigma.shape == (5,)
        loaded = sorted(m for m in sys.modules if m == "torch" or m.startswith(("torch.", "train")))
        print(loaded)
        assert not loaded, loaded
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_scene_kinds_track_the_model_registry():
    # a new scene kind in train.checkpoint.MODEL_KINDS must be added to metadata.SCENE_KINDS
    assert set(MODEL_KINDS) - {metadata.IMAGE_KIND} <= set(metadata.SCENE_KINDS)
    assert metadata.IMAGE_KIND in MODEL_KINDS and "nerf" in metadata.SCENE_KINDS


def test_open_model_attributes(scene_file, image_file):
    scene = runtime.open_model(scene_file)
    assert scene.path == scene_file and scene.kind == "nerf" and not scene.is_image
    assert scene.metadata == runtime.read_metadata(scene_file)
    assert scene.providers == ["CPUExecutionProvider"]
    assert [i.name for i in scene.session.get_inputs()] == ["points", "directions"]
    image = runtime.open_model(image_file)
    assert image.kind == "image" and image.is_image and image.metadata["image_size"] == [6, 10]


def test_threads_default_to_the_usable_cores(scene_file):
    options = runtime.open_model(scene_file).session.get_session_options()
    assert options.intra_op_num_threads == runtime.default_threads()
    assert runtime.open_model(scene_file, threads=1).session.get_session_options() \
        .intra_op_num_threads == 1
    with pytest.raises(ValueError, match="threads"):
        runtime.open_model(scene_file, threads=0)


def test_run_chunk_shapes_and_dtypes(scene_file):
    model = runtime.open_model(scene_file)
    rng = np.random.default_rng(0)
    points, directions = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))  # float64 in
    rgb, sigma = model.run_chunk(points, directions)
    assert rgb.shape == (7, 3) and sigma.shape == (7,)
    assert rgb.dtype == sigma.dtype == np.float32
    assert np.all((rgb > 0) & (rgb < 1))
    # a direction's length does not matter: the graph normalises it
    rgb_long, sigma_long = model.run_chunk(points, 5.0 * directions)
    np.testing.assert_allclose(rgb_long, rgb, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(sigma_long, sigma, atol=1e-6, rtol=1e-6)
    empty_rgb, empty_sigma = model.run(np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty_rgb.shape == (0, 3) and empty_sigma.shape == (0,)


def test_run_in_chunks_equals_one_call(scene_file, image_file):
    model = runtime.open_model(scene_file)
    rng = np.random.default_rng(1)
    points, directions = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    whole = model.run_chunk(points, directions)
    for chunk in (1, 7, 50, 1000):  # 7: the last chunk has 1 row
        parts = model.run(points, directions, chunk=chunk)
        for got, want in zip(parts, whole):
            np.testing.assert_allclose(got, want, atol=1e-6, rtol=1e-6)
    image = runtime.open_model(image_file)
    coords = rng.random((23, 2))
    np.testing.assert_allclose(image.run_coords_chunked(coords, 5), image.run_coords(coords),
                               atol=1e-6, rtol=1e-6)


def test_misuse_raises_clear_errors(scene_file, image_file):
    scene, image = runtime.open_model(scene_file), runtime.open_model(image_file)
    with pytest.raises(ValueError, match=r"points must have shape \[n, 3\]"):
        scene.run_chunk(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="same number of rows"):
        scene.run_chunk(np.zeros((4, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="chunk"):
        scene.run(np.zeros((4, 3)), np.zeros((4, 3)), chunk=0)
    with pytest.raises(TypeError, match=r"run\(\) does not apply to kind 'image'; use run_coords"):
        image.run(np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(TypeError, match="use run_chunk/run"):
        scene.run_coords(np.zeros((4, 2)))


def test_unavailable_provider_falls_back_to_cpu_with_a_warning(scene_file, monkeypatch):
    ort = runtime._onnxruntime()
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    with pytest.warns(RuntimeWarning, match="CUDAExecutionProvider is not available"):
        model = runtime.open_model(scene_file, provider="cuda")
    assert model.providers == ["CPUExecutionProvider"]
    assert runtime.resolve_providers("cpu") == ["CPUExecutionProvider"]
    monkeypatch.setattr(ort, "get_available_providers",
                        lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert runtime.resolve_providers("CUDA") == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(UserError, match="unknown provider 'banana'"):
        runtime.resolve_providers("banana")


def test_read_metadata_refuses_missing_and_non_onnx_files(tmp_path):
    one_line_error(runtime.read_metadata, tmp_path / "absent.onnx", "no such model file")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x00\x01 certainly not a protobuf" * 10)
    one_line_error(runtime.read_metadata, corrupt, "not a readable ONNX model")
    one_line_error(runtime.open_model, corrupt, "not a readable ONNX model")


def test_read_metadata_refuses_a_plain_onnx_file(tmp_path):
    graph = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])], "plain",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 3])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, 3])])
    plain = tmp_path / "model.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), plain)
    message = one_line_error(runtime.read_metadata, plain, "")
    assert message == f"{plain}: not a nerf-onnx model (no nerf_onnx_format metadata)"


@pytest.mark.parametrize(("change", "drop", "fragment"), [
    ({"kind": "banana"}, (), "unknown model kind 'banana' (known: image, nerf, fast)"),
    ({"nerf_onnx_format": 2}, (), "nerf_onnx_format 2 is not supported"),
    ({}, ("near", "poses"), "metadata lacks near, poses"),
    ({"intrinsics": [1, 2, 3]}, (), "'intrinsics' should have shape 3×3"),
    ({"poses": []}, (), "'poses' should have shape N×4×4"),
])
def test_read_metadata_validates_the_contract(scene_file, tmp_path, change, drop, fragment):
    path = with_metadata(scene_file, tmp_path / "edited.onnx", change, drop)
    one_line_error(runtime.read_metadata, path, fragment)


def test_non_json_metadata(scene_file, tmp_path):
    path = with_metadata(scene_file, tmp_path / "bad.onnx", {}, raw={"near": "not json"})
    one_line_error(runtime.read_metadata, path, "metadata 'near' is not JSON")
    # someone else's non-JSON property is kept as text, not refused
    path = with_metadata(scene_file, tmp_path / "extra.onnx", {}, raw={"author": "ann"})
    assert runtime.read_metadata(path)["author"] == "ann"


def test_graph_that_does_not_match_its_kind_is_refused(scene_file, tmp_path):
    path = with_metadata(scene_file, tmp_path / "liar.onnx",
                         {"kind": "image", "image_size": [4, 4], "psnr": None})
    one_line_error(runtime.open_model, path, "does not match kind 'image'")


def test_int8_quantises_every_matmul_and_keeps_the_contract(scene_file, tmp_path):
    quantized = tmp_path / "int8.onnx"
    runtime.quantize_int8(scene_file, quantized)
    ops = {node.op_type for node in onnx.load(quantized).graph.node}
    assert "MatMulInteger" in ops and not ops & {"Gemm", "MatMul"}, ops
    fp32 = runtime.open_model(scene_file)
    int8 = runtime.open_model(scene_file, precision="int8")
    assert int8.precision == "int8" and fp32.precision == "fp32"
    assert int8.metadata == fp32.metadata and int8.kind == "nerf"
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (4096, 3)).astype(np.float32)
    directions = rng.normal(size=(4096, 3)).astype(np.float32)
    (rgb_a, sigma_a), (rgb_b, sigma_b) = (m.run(points, directions) for m in (fp32, int8))
    assert np.abs(rgb_b - rgb_a).max() > 0  # it really runs the quantised graph
    # int8 weights and per-call uint8 activations: ~1 % of each layer's range
    np.testing.assert_allclose(rgb_b, rgb_a, atol=0.02, rtol=0)
    np.testing.assert_allclose(sigma_b, sigma_a, atol=0.05 * np.abs(sigma_a).max(), rtol=0)


def test_int8_image_model_and_bad_precision(image_file):
    coords = np.random.default_rng(1).uniform(0, 1, (500, 2)).astype(np.float32)
    fp32 = runtime.open_model(image_file).run_coords(coords)
    int8 = runtime.open_model(image_file, precision="int8").run_coords(coords)
    np.testing.assert_allclose(int8, fp32, atol=0.02, rtol=0)
    with pytest.raises(ValueError, match="precision must be one of"):
        runtime.open_model(image_file, precision="fp16")

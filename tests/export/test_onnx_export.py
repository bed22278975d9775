"""export/onnx_export.py: the exported graph agrees with the torch reference, carries its metadata,
and stands alone (weights embedded, valid ONNX)."""

from __future__ import annotations

import json
import math

import numpy as np
import onnx
import pytest
import torch

from export import onnx_export
from export.format import metadata, runtime
from export.format.errors import UserError
from train import checkpoint
from train.checkpoint import save_checkpoint
from train.fast import FastConfig, FastField
from train.models import ImageMLP, ImageMLPConfig, NerfConfig, NerfMLP
from train.rays import get_rays
from train.rendering import one_forward_pass, volumetric_rendering
from train.sampling import stratified_sampling

ATOL = RTOL = 1e-5  # the parity contract: ORT within 1e-5 (abs and rel) of torch, fp32
H = W = 24
N_SAMPLES = 32
NEAR, FAR = 0.5, 2.5


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world [4, 4], OpenCV axes: z towards `target`, y down, x right."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack((right, down, forward), axis=1)
    pose[:3, 3] = eye
    return pose


def scene_render_config() -> dict:
    poses = [look_at((1.5 * math.cos(a), 1.5 * math.sin(a), 0.4)) for a in (0.3, 2.0, 4.1)]
    return {
        "near": NEAR, "far": FAR, "n_samples": N_SAMPLES, "height": H, "width": W,
        "intrinsics": [[30.0, 0.0, W / 2], [0.0, 30.0, H / 2], [0.0, 0.0, 1.0]],
        "poses": [p.tolist() for p in poses], "background": [0.0, 0.0, 0.0],
        "scene_center": [0.0, 0.0, 0.0], "scene_radius": 1.5, "preset": "test",
    }


def exported(tmp_path_factory, name, kind, model, render_config, metrics):
    folder = tmp_path_factory.mktemp(name)
    save_checkpoint(folder / "checkpoint.pt", kind=kind, model=model,
                    render_config=render_config, iteration=7, metrics=metrics)
    out = onnx_export.export_checkpoint(folder / "checkpoint.pt", folder / "model.onnx")
    if kind != "image":
        # one large torch call before the reference ones: the first large torch.sin after an
        # export was seen to be transiently inexact (see onnx_export.check_parity)
        with torch.no_grad():
            model.eval().forward_raw(*(torch.from_numpy(a) for a in scene_inputs(32768, 9)))
    return model.eval(), out


@pytest.fixture(scope="module")
def small_nerf(tmp_path_factory):
    torch.manual_seed(1)
    return exported(tmp_path_factory, "small", "nerf", NerfMLP(NerfConfig(width=32)),
                    scene_render_config(), {"test_psnr": 23.5})


@pytest.fixture(scope="module")
def full_nerf(tmp_path_factory):
    torch.manual_seed(2)
    return exported(tmp_path_factory, "full", "nerf", NerfMLP(NerfConfig()),
                    scene_render_config(), {"test_psnr": 25.0})


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    torch.manual_seed(3)
    return exported(tmp_path_factory, "image", "image", ImageMLP(ImageMLPConfig(6)),
                    {"image_size": [20, 30]}, {"psnr": 27.25})


@pytest.fixture(params=["small_nerf", "full_nerf"])
def nerf(request):
    return request.getfixturevalue(request.param)


def scene_inputs(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points in the scene's box (centre 0, radius 1.5) and raw, un-normalised directions."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
    directions = (rng.normal(size=(n, 3)) * rng.uniform(0.2, 3.0, (n, 1))).astype(np.float32)
    return points, directions


# (chunk, n): n = 1 is a single-row graph call; the others end on a short chunk
CHUNKS = [(1, 1), (1, 5), (1000, 2500), (32768, 32768 + 123)]


@pytest.mark.parametrize(("chunk", "n"), CHUNKS)
def test_scene_parity_with_torch(nerf, chunk, n):
    model, path = nerf
    points, directions = scene_inputs(n)
    rgb, sigma = runtime.open_model(path).run(points, directions, chunk=chunk)
    with torch.no_grad():
        rgb_ref, sigma_ref = model.forward_raw(torch.from_numpy(points),
                                               torch.from_numpy(directions))
    assert rgb.shape == (n, 3) and sigma.shape == (n,)
    np.testing.assert_allclose(rgb, rgb_ref.numpy(), atol=ATOL, rtol=RTOL)
    np.testing.assert_allclose(sigma, sigma_ref.numpy(), atol=ATOL, rtol=RTOL)


@pytest.mark.parametrize(("chunk", "n"), CHUNKS)
def test_image_parity_with_torch(image, chunk, n):
    model, path = image
    coords = np.random.default_rng(4).random((n, 2), dtype=np.float32)
    rgb = runtime.open_model(path).run_coords_chunked(coords, chunk)
    with torch.no_grad():
        rgb_ref = model.forward_coords(torch.from_numpy(coords)).numpy()
    assert rgb.shape == (n, 3)
    np.testing.assert_allclose(rgb, rgb_ref, atol=ATOL, rtol=RTOL)


def test_full_image_from_onnx_chunks_matches_one_forward_pass(nerf):
    """ORT per chunk (1000 rows, last one short) + torch compositing == the torch pipeline."""
    model, path = nerf
    config = scene_render_config()
    K = torch.tensor(config["intrinsics"], dtype=torch.float32)
    pose = torch.tensor(config["poses"][0], dtype=torch.float32)
    origins, directions = get_rays(H, W, K, pose)
    points, depths = stratified_sampling(origins, directions, NEAR, FAR, N_SAMPLES)
    per_sample = directions.unsqueeze(-2).expand(points.shape)  # raw: the graph normalises
    rgb, sigma = runtime.open_model(path).run(points.reshape(-1, 3).numpy(),
                                              per_sample.reshape(-1, 3).numpy(), chunk=1000)
    assert (H * W * N_SAMPLES) % 1000  # the last chunk really is short
    ours = volumetric_rendering(torch.from_numpy(rgb).reshape(H, W, N_SAMPLES, 3),
                                torch.from_numpy(sigma).reshape(H, W, N_SAMPLES), depths)
    with torch.no_grad():
        reference = one_forward_pass(H, W, K, pose, NEAR, FAR, N_SAMPLES, model, chunksize=4096)
    assert ours.rgb.shape == (H, W, 3)
    # not one dominant sample per ray: many samples' colours really are mixed
    assert reference.weights.max(dim=-1).values.median() < 0.9
    for name in ("rgb", "depth", "opacity"):
        np.testing.assert_allclose(getattr(ours, name).numpy(), getattr(reference, name).numpy(),
                                   atol=ATOL, rtol=RTOL, err_msg=name)


def test_graph_signature_is_the_file_contract(small_nerf, image):
    def signature(values):
        return [(v.name, [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim])
                for v in values]

    graph = onnx.load(small_nerf[1]).graph
    assert signature(graph.input) == [("points", ["n", 3]), ("directions", ["n", 3])]
    assert signature(graph.output) == [("rgb", ["n", 3]), ("sigma", ["n", 1])]
    graph = onnx.load(image[1]).graph
    assert signature(graph.input) == [("coords", ["n", 2])]
    assert signature(graph.output) == [("rgb", ["n", 3])]


@pytest.mark.parametrize("which", ["small_nerf", "full_nerf", "image"])
def test_file_is_valid_and_self_contained(request, which):
    _, path = request.getfixturevalue(which)
    onnx.checker.check_model(str(path), full_check=True)
    proto = onnx.load(path, load_external_data=False)
    assert proto.graph.initializer, "weights must be initializers inside the file"
    assert not any(onnx.external_data_helper.uses_external_data(t)
                   for t in proto.graph.initializer)
    assert sorted(p.name for p in path.parent.iterdir()) == ["checkpoint.pt", "model.onnx"]


def test_scene_metadata_round_trips(small_nerf):
    model, path = small_nerf
    metadata = runtime.read_metadata(path)
    expected = onnx_export.build_metadata(
        "nerf", model.config.to_dict(), scene_render_config(), {"test_psnr": 23.5},
        opset=onnx_export.graph_opset(onnx.load(path)), iteration=7)
    assert metadata == expected
    config = scene_render_config()
    assert metadata["nerf_onnx_format"] == 1 and metadata["kind"] == "nerf"
    assert metadata["encoding"] == {"pos_frequencies": 10, "dir_frequencies": 4}
    assert metadata["model_config"] == model.config.to_dict()
    for key in ("near", "far", "n_samples", "height", "width", "intrinsics", "poses",
                "scene_center", "scene_radius", "background"):
        assert metadata[key] == config[key], key
    assert metadata["test_psnr"] == 23.5 and metadata["iteration"] == 7
    assert metadata["producer"].startswith("nerf-onnx ")
    assert metadata["opset"] >= 18
    # every value is JSON text on disk
    for prop in onnx.load(path).metadata_props:
        json.loads(prop.value)


def test_image_metadata_round_trips(image):
    model, path = image
    metadata = runtime.read_metadata(path)
    assert metadata == onnx_export.build_metadata(
        "image", model.config.to_dict(), {"image_size": [20, 30]}, {"psnr": 27.25},
        opset=metadata["opset"], iteration=7)
    assert metadata["image_size"] == [20, 30]
    assert (metadata["height"], metadata["width"]) == (20, 30)
    assert metadata["encoding"] == {"num_frequencies": 6}
    assert metadata["psnr"] == 27.25


def test_metadata_defaults_for_missing_fields():
    config = scene_render_config()
    for key in ("scene_center", "scene_radius", "background", "n_samples"):
        del config[key]
    metadata = onnx_export.build_metadata("nerf", NerfConfig().to_dict(), config, {})
    assert metadata["scene_center"] == [0.0, 0.0, 0.0]
    assert metadata["background"] == [0.0, 0.0, 0.0]
    assert metadata["n_samples"] == 64
    # cameras at distance d = 1.55 see a sphere of radius min(d − near, far − d) = 2.5 − d
    assert metadata["scene_radius"] == pytest.approx(FAR - math.hypot(1.5, 0.4))
    assert metadata["test_psnr"] is None and metadata["iteration"] is None


@pytest.mark.parametrize(("change", "message"), [
    ({"near": None}, "lacks near"),
    ({"intrinsics": [[1.0, 0.0], [0.0, 1.0]]}, "'intrinsics' should have shape 3×3"),
    ({"poses": []}, "'poses' should have shape N×4×4"),
    ({"near": 3.0}, "near < far"),
])
def test_metadata_rejects_bad_render_config(change, message):
    config = {**scene_render_config(), **change}
    with pytest.raises(UserError, match=message) as error:
        onnx_export.build_metadata("nerf", NerfConfig().to_dict(), config, source="ck.pt")
    assert str(error.value).startswith("ck.pt: ")


class LaterMLP(NerfMLP):
    """Stand-in for a later scene kind: a different module with the same forward_raw."""


def test_a_new_scene_kind_exports_unchanged(tmp_path, monkeypatch):
    monkeypatch.setitem(checkpoint.MODEL_KINDS, "later", (NerfConfig, LaterMLP))
    monkeypatch.setattr(metadata, "SCENE_KINDS", (*metadata.SCENE_KINDS, "later"))
    torch.manual_seed(5)
    model = LaterMLP(NerfConfig(width=16, depth=3, skip=1, color_width=8)).eval()
    out = onnx_export.export_model(model, "later", scene_render_config(), {}, tmp_path / "f.onnx")
    opened = runtime.open_model(out)
    assert opened.kind == "later" and not opened.is_image
    points, directions = scene_inputs(300)
    rgb, sigma = opened.run(points, directions)
    with torch.no_grad():
        rgb_ref, sigma_ref = model.forward_raw(torch.from_numpy(points),
                                               torch.from_numpy(directions))
    np.testing.assert_allclose(rgb, rgb_ref.numpy(), atol=ATOL, rtol=RTOL)
    np.testing.assert_allclose(sigma, sigma_ref.numpy(), atol=ATOL, rtol=RTOL)


def test_a_fast_field_exports_its_grids_as_atlas_tiles_within_the_parity_contract(
        tmp_path_factory):
    """The fast field's graph stores each grid level as its atlas tiles (train/atlas.py
    `tile_grid`), not as the 3D grid, and looks every level up with one bilinear 2D
    GridSample; onnxruntime stays within the parity contract of torch's evaluating model,
    on levels whose atlases are not small (non-power-of-two sides, one a slice deep) and on
    points inside, on and outside the box."""
    torch.manual_seed(0)
    field = FastField(FastConfig(radius=(0.9, 1.1, 1.0), occupancy_resolution=8,
                                 resolutions=(8, (60, 44, 70), (96, 80, 33), (5, 3, 1))))
    with torch.no_grad():
        for grid in field.grids:
            grid.uniform_(-1.0, 1.0)
    model, path = exported(tmp_path_factory, "fast", "fast", field, scene_render_config(),
                           {"test_psnr": None})
    graph = onnx.load(path).graph
    stored = {t.name: tuple(t.dims) for t in graph.initializer}
    assert not any("grids" in name or len(dims) == 5 for name, dims in stored.items())
    # the large levels' tiles as stored (onnxruntime pairs them at load); the exporter folds
    # the small levels' atlases into constants of their own
    assert {"model.export_tiles_1", "model.export_tiles_2"} <= set(stored)
    shapes = {v.name: len(v.type.tensor_type.shape.dim) for v in graph.value_info}
    shapes.update({name: len(dims) for name, dims in stored.items()})
    lookups = [node for node in graph.node if node.op_type == "GridSample"]
    assert len(lookups) == len(field.grids)
    assert all(shapes.get(node.input[0]) == 4 for node in lookups)  # [1, 2C, height, width]
    points, directions = scene_inputs(20_000, seed=3)
    points[:100] *= 1.5  # some outside the box
    rgb, sigma = runtime.open_model(path).run(points, directions)
    with torch.no_grad():
        rgb_ref, sigma_ref = model.forward_raw(torch.from_numpy(points),
                                               torch.from_numpy(directions))
    np.testing.assert_allclose(rgb, rgb_ref.numpy(), atol=ATOL, rtol=RTOL)
    np.testing.assert_allclose(sigma, sigma_ref.numpy(), atol=ATOL, rtol=RTOL)


@pytest.mark.parametrize("chunk", [7, 100_000])
def test_the_fast_graph_encodes_each_ray_s_direction_once_and_matches_torch(tmp_path_factory,
                                                                            chunk):
    """Samples passed ray-major, as every renderer passes them: the exported graph encodes a
    run of equal directions once (its Sin sees one row a run: the graph's own intermediate,
    made an output) and stays within the parity contract, also where a chunk of 7 splits a
    ray's samples between calls."""
    torch.manual_seed(0)
    field = FastField(FastConfig(radius=1.5, resolutions=(8, 12), occupancy_resolution=8))
    with torch.no_grad():
        for p in field.parameters():
            p.normal_(0.0, 0.5)
    model, path = exported(tmp_path_factory, "fast_rays", "fast", field, scene_render_config(),
                           {"test_psnr": None})
    rng = np.random.default_rng(4)
    counts = rng.integers(1, 40, 50)
    points = rng.uniform(-1.5, 1.5, (int(counts.sum()), 3)).astype(np.float32)
    directions = np.repeat(rng.normal(size=(50, 3)).astype(np.float32), counts, axis=0)
    rgb, sigma = runtime.open_model(path).run(points, directions, chunk=chunk)
    with torch.no_grad():
        rgb_ref, sigma_ref = model.forward_raw(torch.from_numpy(points),
                                               torch.from_numpy(directions))
    np.testing.assert_allclose(rgb, rgb_ref.numpy(), atol=ATOL, rtol=RTOL)
    np.testing.assert_allclose(sigma, sigma_ref.numpy(), atol=ATOL, rtol=RTOL)
    if chunk == 7:
        return
    graph = onnx.load(path)
    sines = [node for node in graph.graph.node if node.op_type == "Sin"]
    assert len(sines) == 1
    graph.graph.output.append(onnx.helper.make_tensor_value_info(sines[0].output[0],
                                                                 onnx.TensorProto.FLOAT, None))
    import onnxruntime as ort
    session = ort.InferenceSession(graph.SerializeToString(), providers=["CPUExecutionProvider"])
    encoded = session.run([sines[0].output[0]], {"points": points, "directions": directions})[0]
    assert encoded.shape[0] == 50


def test_lookup_3d_exports_the_grids_as_they_are_and_passes_the_check(tmp_path, capsys, battery):
    """`nerf-export --lookup 3d`: every level a 3D GridSample on the grid itself (what the
    browser can load when an atlas export's atlases would not fit), within the parity check
    against torch's own 3D lookup; a model without grids refuses the option by name."""
    from export import cli

    torch.manual_seed(0)
    field = FastField(FastConfig(radius=(0.9, 1.1, 1.0), occupancy_resolution=8,
                                 resolutions=(8, (60, 44, 70), (96, 80, 33))))
    with torch.no_grad():
        for grid in field.grids:
            grid.uniform_(-1.0, 1.0)
    save_checkpoint(tmp_path / "checkpoint.pt", kind="fast", model=field,
                    render_config=scene_render_config(), iteration=1)
    out = tmp_path / "model.onnx"
    assert cli.main([str(tmp_path / "checkpoint.pt"), "-o", str(out), "--lookup", "3d",
                     "--check"]) == 0
    assert "parity: ok" in capsys.readouterr().out
    graph = onnx.load(out).graph
    stored = {t.name: tuple(t.dims) for t in graph.initializer}
    assert not any("export_tiles" in name for name in stored)
    grids = [dims for dims in stored.values() if len(dims) == 5]
    assert sorted(grids) == sorted(tuple(g.shape) for g in field.grids)
    assert sum(node.op_type == "GridSample" for node in graph.node) == len(field.grids)

    course = tmp_path / "course.pt"
    save_checkpoint(course, kind="nerf", model=NerfMLP(NerfConfig(width=8, depth=2)),
                    render_config=scene_render_config(), iteration=1)
    battery.refused(capsys, lambda: cli.main([str(course), "-o", str(tmp_path / "c.onnx"),
                                              "--lookup", "3d"]), "--lookup 3d", "no grids")


@pytest.mark.parametrize(("width", "alike"), [(8192, True), (5166, False)])
def test_torch_and_onnxruntime_place_points_alike_in_an_atlas_whose_sides_are_powers_of_two(
        width, alike):
    """Why the fast field's atlases have sides that are powers of two (train/atlas.py
    `atlas_tiles`): torch's and onnxruntime's bilinear GridSample turn a normalised position
    into a texel position in different float32 steps, which agree to the bit only then; on a
    side as long as fern's finest atlas they otherwise differ by ~10⁻³ texel."""
    from onnx import TensorProto, helper

    generator = torch.Generator().manual_seed(0)
    image = torch.randn(1, 1, 64, width, generator=generator)
    grid = (torch.rand(1, 1, 20_000, 2, generator=generator) * 2 - 1)
    expected = torch.nn.functional.grid_sample(image, grid, mode="bilinear",
                                               padding_mode="zeros", align_corners=False)
    node = helper.make_node("GridSample", ["X", "grid"], ["Y"], mode="linear",
                            padding_mode="zeros", align_corners=0)
    graph = helper.make_graph(
        [node], "g", [helper.make_tensor_value_info(n, TensorProto.FLOAT, None)
                      for n in ("X", "grid")],
        [helper.make_tensor_value_info("Y", TensorProto.FLOAT, None)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)])
    import onnxruntime as ort
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    got = session.run(None, {"X": image.numpy(), "grid": grid.numpy()})[0]
    difference = float(np.abs(got - expected.numpy()).max())
    if alike:
        assert difference <= 1e-6, difference  # the bilinear weights' rounding only
    else:
        assert difference > ATOL, difference


def test_export_does_not_touch_the_callers_model(tmp_path):
    model = ImageMLP(ImageMLPConfig(2, 8)).train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    onnx_export.export_model(model, "image", {"image_size": [4, 4]}, {}, tmp_path / "i.onnx",
                             opset=18)
    assert model.training
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert runtime.read_metadata(tmp_path / "i.onnx")["opset"] == 18
    assert onnx_export.graph_opset(onnx.load(tmp_path / "i.onnx")) == 18


def test_an_opset_the_exporter_cannot_reach_is_refused(tmp_path):
    # the exporter would silently hand back opset 18 for 30: we refuse instead
    with pytest.raises(UserError, match="cannot export at opset 30"):
        onnx_export.export_model(ImageMLP(ImageMLPConfig(1, 4)), "image",
                                 {"image_size": [4, 4]}, {}, tmp_path / "i.onnx", opset=30)
    assert list(tmp_path.iterdir()) == []


def test_unknown_kind_is_refused(tmp_path):
    with pytest.raises(UserError, match="unknown model kind 'banana'"):
        onnx_export.export_model(NerfMLP(NerfConfig(width=8)), "banana", scene_render_config(),
                                 {}, tmp_path / "x.onnx")

"""The browser viewer (viewer/site.py, viewer/web/) in Debian's headless Chromium: the page's
refined frames against `nerf-view --headless` of the same cameras, for a course model, a
forward-facing fast model and an unbounded (contracted) one with occupancy skipping; a screenshot of the page; file:// and bad
input. Skips with the reason where Chromium, playwright or onnxruntime-web is missing."""

from __future__ import annotations

import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from export.format.conventions import pose_to_data_frame, to_file_intrinsics
from export.format.runtime import open_model
from export.format.scene_model import forward_scene_model
from export.onnx_export import export_checkpoint
from tests.viewer.test_forward_scene import slab_field
from tests.viewer.test_unbounded_scene import render_config as unbounded_render_config
from tests.viewer.test_unbounded_scene import shell_field, unbounded_cameras
from train.checkpoint import save_checkpoint
from train.models import NerfConfig, NerfMLP
from train.procedural import procedural_intrinsics, procedural_poses
from viewer import cli
from viewer.headless import HeadlessRenderer
from viewer.pipeline import to_uint8
from viewer.site import RUNTIME, site_server, write_site

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
playwright = pytest.importorskip("playwright.sync_api",
                                 reason="playwright is not installed (the [test] extra)")
if CHROMIUM is None:
    pytest.skip("no chromium on PATH (CI installs Debian's chromium)", allow_module_level=True)
if not (RUNTIME / "ort.wasm.min.mjs").is_file():
    pytest.skip(f"onnxruntime-web is not installed in {RUNTIME} (make web)",
                allow_module_level=True)

CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-quic"]
"""Root in a container: no sandbox; WebGL2 through SwiftShader; no calls out of a closed net."""
RENDER = """async (c) => { const r = await nerfViewer.render(c);
                          return {width: r.width, height: r.height, rgba: Array.from(r.rgba),
                                  samples: r.samplesPerRay}; }"""


def course_model(folder: Path) -> Path:
    """A small random NeRF (the course kind), 24×24, 32 samples."""
    torch.manual_seed(0)
    nerf = NerfMLP(NerfConfig(width=32, color_width=16))
    render_config = {"near": 0.667, "far": 2.0, "n_samples": 32, "height": 24, "width": 24,
                     "intrinsics": procedural_intrinsics(24).tolist(),
                     "poses": procedural_poses(4, seed=1).tolist(), "scene_center": [0, 0, 0],
                     "scene_radius": 1.344, "background": [1.0, 1.0, 1.0]}
    save_checkpoint(folder / "course.pt", kind="nerf", model=nerf, render_config=render_config,
                    iteration=0)
    export_checkpoint(folder / "course.pt", folder / "course.onnx")
    return folder / "course.onnx"


def unbounded_model(folder: Path) -> Path:
    """A random fast field over the contracted cube, hollowed (tests/viewer/
    test_unbounded_scene.py), with a data frame that is not the model's."""
    poses, K = unbounded_cameras()
    config = unbounded_render_config(poses, K)
    data_from_world = np.diag([3.0, 3.0, 3.0, 1.0])
    data_from_world[:3, 3] = [1.0, 2.0, -0.5]
    config["data_from_world"] = data_from_world.tolist()
    save_checkpoint(folder / "unbounded.pt", kind="fast", model=shell_field(),
                    render_config=config, iteration=0)
    export_checkpoint(folder / "unbounded.pt", folder / "unbounded.onnx")
    return folder / "unbounded.onnx"


def forward_model(folder: Path, resolutions=(4, (8, 6, 5))) -> Path:
    """A random fast field over a forward-facing capture's NDC box, its occupancy carved to a
    slab (skipping has work to do), with a data frame that is not the model's."""
    H, W, n = 16, 20, 3
    K = np.array([[20.0, 0, W / 2 - 0.5], [0, 20.0, H / 2 - 0.5], [0, 0, 1]])
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.linspace(-0.2, 0.2, n)
    scene_model = forward_scene_model(K, H, W)
    field = slab_field(scene_model, poses, K, H, W, resolutions)
    data_from_world = np.diag([2.0, 2.0, 2.0, 1.0])
    data_from_world[:3, 3] = [0.5, -1.0, 3.0]
    render_config = {"near": 0.0, "far": 1.0, "n_samples": 24, "height": H, "width": W,
                     "intrinsics": K.tolist(), "poses": poses.tolist(),
                     "scene_center": [0.0, 0.0, 2.0], "scene_radius": 2.0,
                     "background": [0.0, 0.0, 0.0], "scene_model": scene_model.to_dict(),
                     "data_from_world": data_from_world.tolist()}
    save_checkpoint(folder / "forward.pt", kind="fast", model=field, render_config=render_config,
                    iteration=0)
    export_checkpoint(folder / "forward.pt", folder / "forward.onnx")
    return folder / "forward.onnx"


@pytest.fixture(scope="module")
def browser():
    with playwright.sync_playwright() as driver:
        chromium = driver.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def sites(tmp_path_factory):
    """Both models, their sites, one server for the folder holding both."""
    folder = tmp_path_factory.mktemp("web")
    models = {"course": course_model(folder), "forward": forward_model(folder),
              "unbounded": unbounded_model(folder)}
    root = folder / "sites"
    root.mkdir()
    for name, model in models.items():
        write_site(model, root / name)
    (root / "index.html").write_text("sites")  # site_server serves a site folder
    (root / "scene.json").write_text("{}")
    server = site_server(root, 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield models, root, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def open_page(browser, url):
    page = browser.new_page()
    errors = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(url)
    page.evaluate("nerfViewer.ready")
    return page, errors


def cameras(metadata) -> list[tuple[np.ndarray, np.ndarray, int, int]]:
    """(pose in the data frame, file K, width, height): the first training camera at its size,
    and the second at another size and aspect."""
    T = np.asarray(metadata["data_from_world"])
    poses = np.asarray(metadata["poses"])
    K = np.asarray(metadata["intrinsics"])
    H, W = metadata["height"], metadata["width"]
    other = K.copy()
    other[0, 0] *= 1.2
    return [(pose_to_data_frame(poses[0], T), to_file_intrinsics(K), W, H),
            (pose_to_data_frame(poses[1], T), to_file_intrinsics(other), W + 6, H - 2)]


@pytest.mark.parametrize("name", ["course", "forward", "unbounded"])
def test_the_page_renders_what_the_headless_viewer_renders(browser, sites, name):
    models, _, url = sites
    model = open_model(models[name])
    page, errors = open_page(browser, f"{url}/{name}/")
    T = np.asarray(model.metadata["data_from_world"])
    background = model.metadata["background"]
    with HeadlessRenderer(model) as renderer:
        for pose, K, width, height in cameras(model.metadata):
            result = page.evaluate(RENDER, {"pose": pose.tolist(), "intrinsics": K.tolist(),
                                            "width": width, "height": height})
            page_rgb = np.asarray(result["rgba"], np.int16).reshape(height, width, 4)[..., :3]
            model_pose = pose_to_data_frame(pose, np.linalg.inv(T))
            K_internal = K.copy()
            K_internal[:2, 2] -= 0.5
            frame = renderer.render(model_pose, height, width, K_internal)
            native = to_uint8(frame.over(background)).astype(np.int16)
            assert native.std() > 2, "a blank reference proves nothing"
            # the goal: max abs difference ≤ 2/255 on 8-bit output (atol 2, rtol 0)
            np.testing.assert_allclose(page_rgb, native, atol=2, rtol=0)
            # the same samples skipped: the page evaluates exactly what the native viewer does
            np.testing.assert_allclose(result["samples"], frame.evaluated_per_pixel, rtol=1e-9)
            if name in ("forward", "unbounded"):
                assert result["samples"] < 0.9 * model.metadata["n_samples"]
    assert not errors, errors
    page.close()


def test_a_screenshot_shows_the_scene(browser, sites, tmp_path):
    _, _, url = sites
    page, errors = open_page(browser, f"{url}/course/")
    page.wait_for_function("document.getElementById('hud').textContent.includes('scale 1/1')",
                           timeout=30_000)
    shot = tmp_path / "page.png"
    page.locator("#view").screenshot(path=str(shot))
    pixels = np.asarray(Image.open(shot).convert("RGB"), np.float32)
    assert pixels.shape[0] >= 24 and pixels.std() > 5, pixels.std()  # the scene, not a flat fill
    # what the canvas shows is the frame of its camera, the right way up: the screenshot,
    # averaged back to the model's 24×24 pixels, against the API's frame of the same camera
    scene = page.evaluate("fetch('scene.json').then((r) => r.json())")
    K = to_file_intrinsics(np.asarray(scene["intrinsics"]))
    frame = page.evaluate(RENDER, {"pose": page.evaluate("nerfViewer.pose()"),
                                   "intrinsics": K.tolist(), "width": 24, "height": 24})
    expected = np.asarray(frame["rgba"], np.float32).reshape(24, 24, 4)[..., :3]
    shown = np.asarray(Image.open(shot).convert("RGB").resize((24, 24), Image.BOX), np.float32)
    assert np.abs(shown - expected).mean() < 6, np.abs(shown - expected).mean()  # 8-bit levels
    assert np.abs(shown[::-1] - expected).mean() > np.abs(shown - expected).mean() + 5
    assert "samples/ray" in page.inner_text("#hud") and not errors, errors
    page.screenshot(path=str(tmp_path / "whole.png"))
    page.close()


def test_a_link_to_the_view_opens_the_same_view_and_a_drag_moves_it(browser, sites):
    _, _, url = sites
    page, errors = open_page(browser, f"{url}/course/")
    start = np.asarray(page.evaluate("nerfViewer.pose()"))
    moved = page.evaluate("nerfViewer.drag(40, -25)")
    assert moved["scale"] >= 4 and moved["width"] < 24, moved  # the reduced moving frame
    assert moved["samples"] == 16, moved  # ... at 16 of the course model's 32 samples a ray
    turned = np.asarray(page.evaluate("nerfViewer.pose()"))
    assert np.abs(turned - start).max() > 0.1
    page.click("#link")
    page.wait_for_function("location.hash.startsWith('#pose=')")
    link = page.evaluate("location.href")
    other, more_errors = open_page(browser, link)
    np.testing.assert_allclose(np.asarray(other.evaluate("nerfViewer.pose()")), turned,
                               atol=1e-5)  # the link holds 7 significant digits
    box = page.locator("#view").bounding_box()  # the mouse, as a person drags
    page.mouse.move(box["x"] + 10, box["y"] + 10)
    page.mouse.down()
    page.mouse.move(box["x"] + 60, box["y"] + 10, steps=5)
    page.mouse.up()
    dragged = np.asarray(page.evaluate("nerfViewer.pose()"))
    assert np.abs(dragged - turned).max() > 0.05
    assert not errors and not more_errors, errors + more_errors
    page.close()
    other.close()


def test_without_cross_origin_isolation_the_page_still_renders(browser, sites):
    """Any static host: no COOP/COEP headers, so one WASM thread; the same frame."""
    _, root, url = sites
    server = site_server(root, 0, isolated=False)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        camera = {"pose": np.eye(4).tolist(), "intrinsics": [[20, 0, 6], [0, 20, 6], [0, 0, 1]],
                  "width": 12, "height": 12}
        plain, errors = open_page(browser, f"http://127.0.0.1:{server.server_address[1]}/course/")
        isolated, _ = open_page(browser, f"{url}/course/")
        assert plain.evaluate("self.crossOriginIsolated") is False
        assert isolated.evaluate("self.crossOriginIsolated") is True
        camera["pose"] = isolated.evaluate("nerfViewer.pose()")
        a, b = (np.asarray(p.evaluate(RENDER, camera)["rgba"]) for p in (plain, isolated))
        np.testing.assert_array_equal(a, b)
        assert not errors, errors
        plain.close()
        isolated.close()
    finally:
        server.shutdown()
        server.server_close()


def test_opened_as_a_file_it_names_the_command_to_run(browser, sites):
    _, root, _ = sites
    page = browser.new_page()
    page.goto((root / "course" / "index.html").as_uri())
    page.wait_for_function("document.getElementById('status').className === 'error'",
                           timeout=10_000)
    assert "nerf-view --serve" in page.inner_text("#status")
    page.close()


def test_the_site_is_the_model_plus_its_page_and_runtime(sites):
    models, root, _ = sites
    site = root / "course"
    extra = sum(p.stat().st_size for p in site.iterdir()) - (site / "model.onnx").stat().st_size
    assert (site / "model.onnx").read_bytes() == models["course"].read_bytes()
    assert extra < 15.5e6, extra  # the goal: the model plus at most ~15 MB


def test_bad_input_is_one_line_and_writes_nothing(sites, tmp_path, capsys, battery):
    models, root, _ = sites
    taken = battery.Earlier(tmp_path / "taken" / "notes.txt")
    battery.refused(capsys, lambda: cli.main([str(models["course"]), "--web",
                                              str(taken.path.parent)]), "not empty", "--overwrite")
    taken.untouched()
    foreign = battery.foreign_onnx(tmp_path / "foreign.onnx")
    battery.refused(capsys, lambda: cli.main([str(foreign), "--web", str(tmp_path / "s")]),
                    "foreign.onnx", "not a nerf-onnx model")
    assert not (tmp_path / "s").exists()
    battery.refused(capsys, lambda: cli.main(["--serve", str(tmp_path)]),
                    "not a site written by")
    battery.refused(capsys, lambda: cli.main(["--web", str(tmp_path / "s")]), "--web needs")
    battery.refused(capsys, lambda: cli.main(["--serve", str(root / "course"), "--port",
                                              "70000"]), "--port", "65535")
    assert cli.main([str(models["course"]), "--web", str(root / "course"), "--overwrite"]) == 0


def test_a_model_that_fails_to_load_says_why_on_the_page(browser, sites, tmp_path):
    _, root, url = sites
    broken = root / "broken"
    shutil.copytree(root / "course", broken)
    (broken / "model.onnx").write_bytes(b"\x08\x07 not an onnx graph")
    page = browser.new_page()
    page.goto(f"{url}/broken/")
    page.wait_for_function("document.getElementById('status').className === 'error'",
                           timeout=20_000)
    assert "session" in page.inner_text("#status").lower() or \
        "model" in page.inner_text("#status").lower(), page.inner_text("#status")
    page.close()


def test_a_model_too_large_for_a_tab_is_refused_up_front(sites, tmp_path, capsys, battery,
                                                        monkeypatch):
    models, _, _ = sites
    monkeypatch.setattr("viewer.site.MAX_MODEL_BYTES", 1000)
    battery.refused(capsys, lambda: cli.main([str(models["course"]), "--web",
                                              str(tmp_path / "s")]),
                    "course.onnx", "more than a browser tab holds")
    assert not (tmp_path / "s").exists()


def test_an_atlas_export_too_large_to_load_is_refused_naming_the_3d_export(
        tmp_path, capsys, battery, monkeypatch):
    """What loading takes in onnxruntime-web's heap: the file, its weights and the atlases an
    atlas export builds from its tiles (a 1008×756 fern model: 4.2 GiB, std::bad_alloc at
    the first frame). Over the limit the site is refused naming `--lookup 3d`; the count is
    checked against the file's initializers and the atlas shapes of its tiled levels."""
    import onnx

    from export.format.atlas import atlas_shape
    from export.format.runtime import read_metadata
    from viewer import site

    model = forward_model(tmp_path, resolutions=(4, (60, 44, 70)))  # a level large enough
    proto = onnx.load(str(model))
    metadata = read_metadata(model)
    size = model.stat().st_size
    needed, atlases = site.web_memory(proto, metadata, size)
    weights = sum(onnx.numpy_helper.to_array(t).nbytes for t in proto.graph.initializer)
    config = metadata["model_config"]
    levels = [int(t.name.rsplit("_", 1)[1]) for t in proto.graph.initializer
              if "export_tiles_" in t.name]
    assert levels == [1]  # the large level's tiles

    def grid_shape(r):  # FastConfig.grid_shape: (x, y, z) cells -> (D, H, W)
        return (r, r, r) if isinstance(r, int) else tuple(r[::-1])

    expected = sum(4 * int(np.prod(atlas_shape(grid_shape(config["resolutions"][i]),
                                               config["features"]))) for i in levels)
    assert (needed, atlases) == (size + weights + expected, expected)
    monkeypatch.setattr(site, "MAX_WEB_MEMORY", needed - 1)
    battery.refused(capsys, lambda: cli.main([str(model), "--web", str(tmp_path / "s")]),
                    "forward.onnx", "onnxruntime-web would need", "--lookup 3d")
    assert not (tmp_path / "s").exists()
    monkeypatch.setattr(site, "MAX_WEB_MEMORY", needed)
    assert cli.main([str(model), "--web", str(tmp_path / "s")]) == 0


def test_renders_asked_at_once_each_get_their_own_frame(browser, sites):
    """The API's frames while the window refines and while another is asked: one at a time
    (they share the session and the buffers), none cancelled, each its own camera."""
    models, _, url = sites
    model = open_model(models["course"])
    page, errors = open_page(browser, f"{url}/course/")
    page.evaluate("nerfViewer.drag(30, 0)")  # the window starts moving and refining
    asked = [{"pose": pose.tolist(), "intrinsics": K.tolist(), "width": w, "height": h}
             for pose, K, w, h in cameras(model.metadata)]
    together = page.evaluate("""async (cameras) => (await Promise.all(cameras.map(
        (c) => nerfViewer.render(c)))).map((r) => Array.from(r.rgba))""", asked)
    for camera, rgba in zip(asked, together):
        alone = page.evaluate(RENDER, camera)["rgba"]
        np.testing.assert_array_equal(rgba, alone)
    assert not errors, errors
    page.close()

"""`nerf-view MODEL.onnx --web SITE_DIR`: a static folder that shows the scene in a browser;
`nerf-view --serve SITE_DIR`: serve it on localhost with the headers WASM threads need.

The site (written in a temporary folder beside SITE_DIR, renamed at the end):

    index.html, viewer.js, rays.js, camera.js, compositor.js, *.frag, quad.vert
                  the page (viewer/web/: ES modules, no build step)
    model.onnx    the model, byte for byte
    scene.json    what the page needs of the metadata, decoded: camera (height, width,
                  intrinsics, training poses), near, far, n_samples, background, scene_model,
                  data_from_world, the occupancy entry as the metadata holds it, and the
                  window's initial orbit (`viewer.pipeline.orbit_camera`)
    ort*.mjs, *.wasm  onnxruntime-web's WASM runtime (ort.wasm.min.mjs, ort-wasm-simd-threaded.mjs
                  and .wasm), copied from viewer/web/node_modules: the version pinned in
                  viewer/web/package-lock.json, installed by `make web` (npm ci); one flat
                  folder, so that --overwrite replaces each file in place

The page runs the same rules as this package (pixel centres, depths, the scene model's warp,
occupancy skipping, the compositing formula and δ_N) in JavaScript and GLSL ES; the tests
compare its frames with `nerf-view --headless` (tests/viewer/test_web.py).
"""

from __future__ import annotations

import functools
import http.server
import json
import math
import re
import shutil
import socketserver
from pathlib import Path

import onnx

from export.format.atlas import atlas_shape, grid_shape
from export.format.errors import UserError, atomic_folder
from export.format.metadata import IMAGE_KIND
from export.format.runtime import read_metadata
from viewer.pipeline import orbit_camera

WEB = Path(__file__).parent / "web"
PAGE_FILES = ("index.html", "viewer.js", "rays.js", "camera.js", "compositor.js",
              "composite.frag", "display.frag", "quad.vert")
RUNTIME = WEB / "node_modules" / "onnxruntime-web" / "dist"
RUNTIME_FILES = ("ort.wasm.min.mjs", "ort-wasm-simd-threaded.mjs", "ort-wasm-simd-threaded.wasm")
MAX_IR_VERSION = 13
"""The newest ONNX IR version the pinned onnxruntime-web (1.31) loads."""
MAX_MODEL_BYTES = 1 << 30
"""A model larger than this is refused up front: the page holds it in memory twice (the fetch
and the WASM heap), and browsers cap a tab's WASM memory at 2–4 GiB."""
SCENE_KEYS = ("height", "width", "intrinsics", "poses", "near", "far", "n_samples",
              "background", "scene_model", "data_from_world", "occupancy", "scene_center",
              "scene_radius")


MAX_WEB_MEMORY = 3 << 30
"""The most that loading a model may take in onnxruntime-web's WASM heap (which holds at most
4 GiB; a chunk's activations and the runtime need the rest): the file's bytes, its weights and
the atlases an atlas export builds from its grid tiles while it loads (`web_memory`). A fern
model of 1008×756 views exported with atlases (4.2 GiB by this count) stopped the page at its
first frame with std::bad_alloc; the same model with 3D lookups (1.6 GiB) and fern's 504×378
model with atlases (1.2 GiB) ran (BENCHMARKS.md, "Session 22")."""
TILES = re.compile(r"export_tiles_(\d+)$")
"""An atlas export's grid tiles: one initializer a level (`FastField.store_tiles_for_export`)."""


def web_memory(proto, metadata: dict, size: int) -> tuple[int, int]:
    """(bytes that loading the model takes in onnxruntime-web: the file, its initializers, and
    the atlases built from its tiles; of them, the atlases'), from the graph's initializer
    shapes and the metadata's grid shapes, without reading any weight."""
    config = metadata.get("model_config", {})
    weights = atlases = 0
    for tensor in proto.graph.initializer:
        itemsize = onnx.helper.tensor_dtype_to_np_dtype(tensor.data_type).itemsize
        weights += itemsize * math.prod(tensor.dims)
        level = TILES.search(tensor.name)
        if level is not None:
            shape = grid_shape(config["resolutions"][int(level.group(1))])
            atlases += itemsize * math.prod(atlas_shape(shape, config["features"]))
    return size + weights + atlases, atlases


def check_web_memory(model: Path, proto, metadata: dict, size: int) -> None:
    """UserError where loading `model` in the browser would not fit (MAX_WEB_MEMORY), naming
    the re-export that would, for an atlas export."""
    needed, atlases = web_memory(proto, metadata, size)
    if needed <= MAX_WEB_MEMORY:
        return
    hint = (f" (its grid tiles become {atlases / 2**30:.1f} GiB of atlases as it loads); "
            f"export it for the browser with nerf-export CHECKPOINT --lookup 3d, which keeps "
            f"the grids as they are" if atlases else "")
    raise UserError(f"{model}: onnxruntime-web would need about {needed / 2**30:.1f} GiB to "
                    f"load it, more than a browser's WebAssembly memory holds (at most "
                    f"{MAX_WEB_MEMORY / 2**30:.0f} GiB here){hint}")


def runtime_files() -> list[Path]:
    """onnxruntime-web's files the site needs; UserError naming the command that installs them."""
    missing = [name for name in RUNTIME_FILES if not (RUNTIME / name).is_file()]
    if missing:
        raise UserError(f"{RUNTIME}: onnxruntime-web is not installed ({', '.join(missing)} "
                        "missing): run `make web` (npm ci in viewer/web)")
    return [RUNTIME / name for name in RUNTIME_FILES]


def scene_document(metadata: dict, name: str) -> dict:
    """scene.json (module docstring) of a scene model's validated metadata."""
    document = {key: metadata[key] for key in SCENE_KEYS if key in metadata}
    camera = orbit_camera(metadata)
    document["orbit"] = {
        "target": camera.target.tolist(), "radius": camera.radius,  # at its reset state
        "azimuth": camera.azimuth, "elevation": camera.elevation, "up": camera.up.tolist(),
        "min_radius": camera.min_radius, "max_radius": camera.max_radius,
        "max_swing": camera.max_swing, "rotate_speed": camera.rotate_speed,
        "pan_speed": camera.pan_speed, "zoom_factor": camera.zoom_factor}
    document["name"] = name
    return document


def write_site(model: str | Path, site: str | Path, overwrite: bool = False) -> Path:
    """Write the site of `model` into `site` (module docstring); returns `site`."""
    model, site = Path(model), Path(site)
    metadata = read_metadata(model)
    if metadata["kind"] == IMAGE_KIND:
        raise UserError(f"{model}: an image model; the web viewer shows scenes")
    size = model.stat().st_size  # before parsing it: protobuf refuses files over 2 GiB
    if size > MAX_MODEL_BYTES:
        raise UserError(f"{model}: {size / 2**20:.1f} MiB is more than a browser tab holds "
                        f"(the page keeps the model twice; at most {MAX_MODEL_BYTES / 2**20:.0f} "
                        "MiB)")
    proto = onnx.load(str(model), load_external_data=False)
    ir_version = proto.ir_version
    check_web_memory(model, proto, metadata, size)
    if ir_version > MAX_IR_VERSION:
        raise UserError(f"{model}: ONNX IR version {ir_version}; the pinned onnxruntime-web reads "
                        f"up to {MAX_IR_VERSION} (re-export it with this project's nerf-export)")
    if site.exists() and (not site.is_dir() or any(site.iterdir())) and not overwrite:
        raise UserError(f"{site}: exists and is not empty (--overwrite replaces the site's files)")
    runtime = runtime_files()
    with atomic_folder(site) as tmp:
        for name in PAGE_FILES:
            shutil.copyfile(WEB / name, tmp / name)
        shutil.copyfile(model, tmp / "model.onnx")
        # runs/fern/model.onnx is "fern" on the page
        name = model.parent.resolve().name if model.stem == "model" else model.stem
        (tmp / "scene.json").write_text(json.dumps(scene_document(metadata, name)) + "\n")
        for path in runtime:
            shutil.copyfile(path, tmp / path.name)
    return site


class SiteHandler(http.server.SimpleHTTPRequestHandler):
    """Static files with the cross-origin isolation headers (COOP/COEP) that let the page use
    WASM threads, the module and wasm MIME types, and no caching (a rewritten site shows)."""

    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map,
                      ".mjs": "text/javascript", ".js": "text/javascript",
                      ".wasm": "application/wasm", ".onnx": "application/octet-stream",
                      ".frag": "text/plain", ".vert": "text/plain"}

    isolated = True
    """Send COOP/COEP (False: as a plain static host would, for the one-thread case)."""

    def end_headers(self):
        if self.isolated:
            self.send_header("Cross-Origin-Opener-Policy", "same-origin")
            self.send_header("Cross-Origin-Embedder-Policy", "require-corp")
        self.send_header("Cache-Control", "no-store")
        super().end_headers()

    def log_message(self, format, *args):  # noqa: A002 - http.server's signature
        pass  # quiet: the page says what it loads


class SiteServer(socketserver.ThreadingMixIn, http.server.HTTPServer):
    daemon_threads = True
    allow_reuse_address = True


def site_server(site: str | Path, port: int = 8000, host: str = "127.0.0.1",
                isolated: bool = True) -> SiteServer:
    """A server of `site` (not yet serving: call serve_forever); port 0 picks a free one.
    isolated=False leaves out the COOP/COEP headers (tests and benchmarks of the one-thread
    page)."""
    site = Path(site)
    if not (site / "index.html").is_file() or not (site / "scene.json").is_file():
        raise UserError(f"{site}: not a site written by `nerf-view MODEL.onnx --web {site}`")
    handler = type("Handler", (SiteHandler,), {"isolated": isolated})
    handler = functools.partial(handler, directory=str(site))
    try:
        return SiteServer((host, port), handler)
    except OSError as error:
        raise UserError(f"--port {port}: cannot listen on {host}:{port} ({error.strerror})") from None

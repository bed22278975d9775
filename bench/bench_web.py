"""The browser viewer's frame times (issue 28): in headless Chromium (Debian's, SwiftShader
WebGL2, onnxruntime-web's WASM build), the refined frame and the first picture after a move
(the page's reduced frame: 1/4 of the size each way) at 200² and 400², beside the native
headless time of the same model and cameras, in the same run.

    python bench/bench_web.py                                    # the models found in bench/out
    python bench/bench_web.py --model runs/fern/model.onnx --sizes 200,400

The site goes to bench/out/web_<model>/ (rewritten). Served with the COOP/COEP headers, the
page is cross-origin isolated and onnxruntime-web runs min(4, cores) threads; --no-isolation
serves without them (one thread). Runs one after the other; nothing else should run.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np
from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import machine, show_defaults, table  # noqa: E402
from export.format.conventions import pose_to_data_frame, to_file_intrinsics  # noqa: E402
from export.format.runtime import open_model  # noqa: E402
from viewer.headless import HeadlessRenderer  # noqa: E402
from viewer.pipeline import view_intrinsics  # noqa: E402
from viewer.site import site_server, write_site  # noqa: E402

OUT = ROOT / "bench" / "out"
DEFAULT_MODELS = [OUT / "llff_fern_8_900s" / "model.onnx",
                  OUT / "protocol_100_white_300s" / "model.onnx"]
REDUCED = 4
ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]
TIMED = """async (c) => { const start = performance.now(); const r = await nerfViewer.render(c);
  return {ms: performance.now() - start, samples: r.samplesPerRay, times: r.times,
          isolated: self.crossOriginIsolated}; }"""


def file_camera(metadata: dict, size: int):
    """The first training camera as the page's API takes it (data frame, file K), size²."""
    K = view_intrinsics(metadata["intrinsics"], (metadata["height"], metadata["width"]),
                        (size, size))
    pose = pose_to_data_frame(np.asarray(metadata["poses"][0]), metadata["data_from_world"])
    return pose, K, to_file_intrinsics(K)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, action="append", help="model.onnx (repeatable)")
    p.add_argument("--sizes", default="200,400", help="frame sides, comma-separated")
    p.add_argument("--repeats", type=int, default=2, help="timed renders each (best kept)")
    p.add_argument("--no-isolation", action="store_true", help="serve without COOP/COEP")
    args = show_defaults(p).parse_args()
    models = args.model or [m for m in DEFAULT_MODELS if m.is_file()]
    if not models:
        print("skipping: no model (give --model)")
        return 0
    print(f"# {machine()}")
    rows = []
    with sync_playwright() as driver:
        browser = driver.chromium.launch(executable_path=shutil.which("chromium"), args=ARGS)
        for path in models:
            model = open_model(path)
            site = OUT / f"web_{path.parent.name}"
            write_site(path, site, overwrite=True)
            server = site_server(site, 0, isolated=not args.no_isolation)
            threading.Thread(target=server.serve_forever, daemon=True).start()
            page = browser.new_page()
            start = time.perf_counter()
            page.goto(f"http://127.0.0.1:{server.server_address[1]}/")
            page.evaluate("nerfViewer.ready")
            load = time.perf_counter() - start
            with HeadlessRenderer(model) as renderer:
                for size in (int(s) for s in args.sizes.split(",")):
                    pose, K, file_K = file_camera(model.metadata, size)
                    model_pose = np.asarray(model.metadata["poses"][0])
                    native = []
                    for _ in range(args.repeats):
                        t = time.perf_counter()
                        renderer.render(model_pose, size, size, K)
                        native.append(time.perf_counter() - t)
                    small = max(1, round(size / REDUCED))
                    _, _, small_K = file_camera(model.metadata, small)
                    web, moved = [], []
                    for _ in range(args.repeats):
                        web.append(page.evaluate(TIMED, {"pose": pose.tolist(),
                                                         "intrinsics": file_K.tolist(),
                                                         "width": size, "height": size}))
                        moved.append(page.evaluate(TIMED, {"pose": pose.tolist(),
                                                           "intrinsics": small_K.tolist(),
                                                           "width": small, "height": small}))
                    page.evaluate(f"nerfViewer.resize({size}, {size})")
                    page.evaluate("nerfViewer.render", {"pose": pose.tolist(),
                                  "intrinsics": file_K.tolist(), "width": size, "height": size})
                    drags = [page.evaluate("nerfViewer.drag(3, 0)") for _ in range(4)]
                    best = min(web, key=lambda r: r["ms"])
                    first = min(moved, key=lambda r: r["ms"])
                    stages = " / ".join(f"{best['times'][k] / 1000:.1f}"
                                        for k in ("samples", "inference", "composite"))
                    rows.append([path.parent.name, f"{size}²", round(min(native), 2),
                                 round(best["ms"] / 1000, 2),
                                 f"{best['ms'] / 1000 / min(native):.2f}×", stages,
                                 round(best["samples"], 1), f"{small}²", round(first["ms"]),
                                 f"1/{drags[-1]['scale']}", round(np.median([d["ms"] for d in drags[1:]])),
                                 "yes" if best["isolated"] else "no", round(load, 1)])
                    print(table(HEADER, rows[-1:]), flush=True)
            page.close()
            server.shutdown()
            server.server_close()
        browser.close()
    print(table(HEADER, rows))
    return 0


HEADER = ["model", "frame", "native exact s", "page refined s", "page / native",
          "page samples / inference / composite s", "samples per ray", "1/4 frame",
          "1/4 frame ms", "drag: scale chosen", "drag: first picture ms (median of 3)",
          "isolated (threads)", "page load s"]


if __name__ == "__main__":
    raise SystemExit(main())

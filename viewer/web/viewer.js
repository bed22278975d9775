// The browser viewer: rays and samples by the rules of viewer/ (rays.js), the ONNX graph through
// onnxruntime-web per chunk, compositing in WebGL2 (compositor.js), an orbit camera (camera.js)
// with progressive refinement. `window.nerfViewer` is the page's API (README, "The browser
// viewer"): `await nerfViewer.ready`, `await nerfViewer.render({pose, intrinsics, width, height})`.
import * as ort from "./ort.wasm.min.mjs";
import { OrbitCamera } from "./camera.js";
import { Compositor } from "./compositor.js";
import { OccupancyGrid, cameraRays, chunkSamples, poseFromDataFrame, poseToDataFrame,
  sampleDepths, warpRays } from "./rays.js";

const CHUNK = 65536;        // samples per onnxruntime call
const REDUCED = 4;          // the moving frame is 1/REDUCED of the size each way
const STILL_MS = 150;       // refine once the camera has been still this long
const MOVING_BUDGET_MS = 100;  // the moving frame aims at this
const MOVING_SHARE = 0.25;  // ... with this share of the samples a ray (viewer/pipeline.py's rule)
const MIN_MOVING_SAMPLES = 16;

// Samples a ray of a moving frame (viewer/pipeline.py moving_samples_for).
function movingSamples(n) {
  return Math.max(Math.min(MIN_MOVING_SAMPLES, n), Math.round(n * MOVING_SHARE));
}

const status = document.getElementById("status");
const hud = document.getElementById("hud");
const canvas = document.getElementById("view");

function say(text, error = false) {
  status.textContent = text;
  status.className = error ? "error" : "";
}

class Viewer {
  static async open() {
    const scene = await (await fetch("scene.json")).json();
    ort.env.wasm.wasmPaths = new URL("./", import.meta.url).href;
    ort.env.wasm.numThreads = self.crossOriginIsolated ? Math.min(4, navigator.hardwareConcurrency || 1) : 1;
    const session = await ort.InferenceSession.create("model.onnx", { executionProviders: ["wasm"] });
    const compositor = await Compositor.create(canvas, scene.n_samples);
    return new Viewer(scene, session, compositor);
  }

  constructor(scene, session, compositor) {
    this.scene = scene;
    this.session = session;
    this.compositor = compositor;
    this.depths = sampleDepths(scene.n_samples, scene.near, scene.far, scene.scene_model);
    this.movingDepths = sampleDepths(movingSamples(scene.n_samples), scene.near, scene.far,
      scene.scene_model);
    this.contracted = scene.scene_model.kind === "unbounded";
    this.grid = scene.occupancy ? new OccupancyGrid(scene.occupancy) : null;
    this.camera = new OrbitCamera(scene.orbit);
    this.generation = 0;  // a camera change cancels the window's frame in flight
    this.queue = Promise.resolve();  // one frame at a time: they share the session and buffers
  }

  // Run task() after every frame queued before it; resolves to what it returns.
  exclusive(task) {
    const run = this.queue.then(task);
    this.queue = run.catch(() => {});
    return run;
  }

  // K [3, 3] (pixel centres at integers) of a view height × width (conventions.view_intrinsics)
  viewIntrinsics(height, width) {
    const [H, W] = [this.scene.height, this.scene.width];
    const K = this.scene.intrinsics.map((row) => row.slice());
    K[0][2] += 0.5; K[1][2] += 0.5;  // image-plane coordinates, where scaling is exact
    if (height * W === width * H) {
      K[0][0] *= width / W; K[0][2] *= width / W; K[1][1] *= height / H; K[1][2] *= height / H;
    } else {
      const s = height / H;
      K[0][0] *= s; K[0][2] *= s; K[1][1] *= s; K[1][2] *= s;
      K[0][2] += 0.5 * (width - W * s);
    }
    K[0][2] -= 0.5; K[1][2] -= 0.5;
    return K;
  }

  // Render pose (model frame) with K (internal) into the compositor's frame at `depths` (the
  // model's samples unless given); resolves to the samples evaluated per ray, or
  // (cancellable) null when the camera changed meanwhile. Call through exclusive().
  async renderFrame(pose, K, width, height, cancellable = true, depths = this.depths) {
    const generation = this.generation;
    const cancelled = () => cancellable && generation !== this.generation;
    const rays = warpRays(this.scene.scene_model, ...Object.values(cameraRays(height, width, K, pose)));
    const N = depths.length;
    const compositor = this.compositor;
    compositor.begin(width, height, depths);
    const rows = Math.max(1, Math.min(compositor.rowsPerBand(width), Math.floor(4 * CHUNK / (N * width)) || 1));
    let evaluated = 0;
    const times = { samples: 0, inference: 0, composite: 0 };
    let clock = performance.now();
    const lap = (stage) => { const now = performance.now(); times[stage] += now - clock; clock = now; };
    for (let row = 0; row < height; row += rows) {
      const count = Math.min(rows, height - row);
      const samples = chunkSamples(rays, row * width, count * width, depths, this.grid,
        this.contracted);
      lap("samples");
      const size = count * width * N * 4;
      if (!this.band || this.band.length < size) this.band = new Float32Array(size);
      const band = this.band.subarray(0, size);
      band.fill(0);  // skipped samples: σ = 0 adds exactly nothing
      for (let s = 0; s < samples.count; s += CHUNK) {
        const k = Math.min(CHUNK, samples.count - s);
        const outputs = await this.session.run({
          points: new ort.Tensor("float32", samples.points.subarray(3 * s, 3 * (s + k)), [k, 3]),
          directions: new ort.Tensor("float32", samples.dirs.subarray(3 * s, 3 * (s + k)), [k, 3]),
        });
        lap("inference");
        if (cancelled()) return null;
        const rgb = outputs.rgb.data, sigma = outputs.sigma.data;
        for (let j = 0; j < k; j++) {
          const o = 4 * samples.slot[s + j];
          band[o] = rgb[3 * j]; band[o + 1] = rgb[3 * j + 1]; band[o + 2] = rgb[3 * j + 2];
          band[o + 3] = sigma[j];
        }
        lap("samples");
      }
      evaluated += samples.count;
      compositor.band(row, count, band);
      lap("composite");
      if (cancelled()) return null;
    }
    this.times = times;
    return evaluated / (width * height);
  }

  // The API's render: pose / intrinsics as in a --poses file (data frame, file convention).
  async render({ pose, intrinsics, width, height }) {
    const K = intrinsics.map((row) => row.slice());
    K[0][2] -= 0.5; K[1][2] -= 0.5;
    const modelPose = poseFromDataFrame(pose, this.scene.data_from_world);
    const [perRay, frame] = await this.exclusive(async () => {
      const evaluated = await this.renderFrame(modelPose, K, width, height, false);
      return [evaluated, this.compositor.read()];
    });
    const bg = this.scene.background;
    const rgba = new Uint8ClampedArray(width * height * 4);
    for (let p = 0; p < width * height; p++) {
      const a = frame[4 * p + 3];
      for (let c = 0; c < 3; c++) {
        const v = Math.min(Math.max(frame[4 * p + c] + (1 - a) * bg[c], 0), 1);
        rgba[4 * p + c] = Math.round(v * 255);
      }
      rgba[4 * p + 3] = 255;
    }
    return { width, height, rgba, samplesPerRay: perRay, times: this.times };
  }
}

// ------------------------------------------------------------------ the page: input and refinement

function parseFragment() {
  const match = /pose=([-0-9.eE,+]+)/.exec(location.hash);
  if (!match) return null;
  const v = match[1].split(",").map(Number);
  if (v.length !== 16 || v.some((x) => !Number.isFinite(x))) return null;
  return [0, 1, 2, 3].map((i) => v.slice(4 * i, 4 * i + 4));
}

function fromPose(viewer, pose) {
  // an orbit camera at the pose's centre looking at the orbit target (OrbitCamera.from_pose)
  const o = viewer.scene.orbit;
  const centre = [pose[0][3], pose[1][3], pose[2][3]];
  const offset = centre.map((v, i) => v - o.target[i]);
  const radius = Math.hypot(...offset);
  if (!(radius > 1e-12)) return viewer.camera;  // a link at the orbit's target: keep the default
  const probe = new OrbitCamera({ ...o, radius, azimuth: 0, elevation: 0 });
  const d = offset.map((v) => v / radius);
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const elevation = (Math.asin(Math.max(-1, Math.min(1, dot(d, probe.up)))) * 180) / Math.PI;
  const azimuth = (Math.atan2(dot(d, probe.e2), dot(d, probe.e1)) * 180) / Math.PI;
  return new OrbitCamera({ ...o, radius, azimuth, elevation });
}

async function main() {
  let viewer;
  try {
    viewer = await Viewer.open();
  } catch (error) {
    say(String(error.message || error), true);
    throw error;
  }
  const scene = viewer.scene;
  canvas.width = scene.width;
  canvas.height = scene.height;
  const shown = Math.max(1, Math.floor(Math.min(960, Math.max(512, scene.width)) / scene.width));
  canvas.style.width = `${scene.width * shown}px`;  // small models shown larger, whole pixels
  const fragment = parseFragment();
  if (fragment) viewer.camera = fromPose(viewer, poseFromDataFrame(fragment, scene.data_from_world));
  say(`${scene.name}: ${scene.width}×${scene.height}, ${scene.n_samples} samples per ray, `
    + `scene model ${scene.scene_model.kind}${viewer.grid ? ", occupancy skipping" : ""}`);

  let moved = true, stillSince = performance.now(), refined = false, busy = false;
  let msPerSample = null;  // the last frame's cost a pixel and sample: the moving frame's scale follows it
  const show = async (scaleDown, moving) => {
    busy = true;
    const depths = moving ? viewer.movingDepths : viewer.depths;
    const width = Math.max(1, Math.round(canvas.width / scaleDown));
    const height = Math.max(1, Math.round(canvas.height / scaleDown));
    const start = performance.now();
    const perRay = await viewer.exclusive(async () => {
      const evaluated = await viewer.renderFrame(viewer.camera.pose(),
        viewer.viewIntrinsics(height, width), width, height, true, depths);
      if (evaluated !== null) viewer.compositor.show(scene.background);
      return evaluated;
    });
    busy = false;
    if (perRay === null) return null;
    const ms = performance.now() - start;
    msPerSample = ms / (width * height * depths.length);
    hud.textContent = `${ms.toFixed(0)} ms · ${depths.length} samples, ${perRay.toFixed(1)} `
      + `samples/ray evaluated · scale 1/${scaleDown}`;
    return { ms, scale: scaleDown, width, height, samples: depths.length, samplesPerRay: perRay };
  };
  // At least 1/REDUCED each way, less where the last frames say 1/REDUCED would miss the budget.
  const movingScale = () => {
    if (msPerSample === null) return REDUCED;
    const ms = msPerSample * viewer.movingDepths.length * canvas.width * canvas.height;
    const needed = Math.sqrt(ms / MOVING_BUDGET_MS);
    return Math.max(REDUCED, Math.ceil(needed));
  };
  const changed = () => { moved = true; stillSince = performance.now(); refined = false; viewer.generation++; };
  const tick = async () => {
    try {
      if (!busy) {
        if (moved) { moved = false; await show(movingScale(), true); }
        else if (!refined && performance.now() - stillSince > STILL_MS) { refined = (await show(1, false)) !== null; }
      }
    } catch (error) {  // shown, and the loop goes on (the next move tries again)
      busy = false;
      refined = true;
      say(`rendering failed: ${error.message || error}`, true);
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
  // For tests and benchmarks: the canvas size, and one drag with the moving frame it shows.
  viewer.resize = (width, height) => { canvas.width = width; canvas.height = height; changed(); };
  viewer.drag = async (dx, dy) => {
    viewer.camera.rotate(dx, dy);
    changed();
    moved = false;
    return show(movingScale(), true);
  };

  let drag = null;
  canvas.addEventListener("pointerdown", (e) => { drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey }; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) viewer.camera.panBy(dx, dy); else viewer.camera.rotate(dx, dy);
    changed();
  });
  canvas.addEventListener("pointerup", () => { drag = null; });
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); viewer.camera.zoom(-Math.sign(e.deltaY)); changed(); }, { passive: false });
  let pinch = null;
  canvas.addEventListener("touchmove", (e) => {
    if (e.touches.length !== 2) { pinch = null; return; }
    const d = Math.hypot(e.touches[0].clientX - e.touches[1].clientX, e.touches[0].clientY - e.touches[1].clientY);
    if (pinch) { viewer.camera.zoom(Math.log(d / pinch) / Math.log(viewer.camera.zoomFactor)); changed(); }
    pinch = d;
    e.preventDefault();
  }, { passive: false });
  document.getElementById("reset").addEventListener("click", () => { viewer.camera.reset(); changed(); });
  document.getElementById("link").addEventListener("click", async () => {
    const pose = poseToDataFrame(viewer.camera.pose(), scene.data_from_world);
    const url = `${location.href.split("#")[0]}#pose=${pose.flat().map((v) => +v.toPrecision(7)).join(",")}`;
    history.replaceState(null, "", url);
    try { await navigator.clipboard.writeText(url); say("link to this view copied"); }
    catch { say(`link to this view: ${url}`); }
  });
  return viewer;
}

const ready = main();
window.nerfViewer = {
  ready: ready.then(() => true),
  render: async (camera) => (await ready).render(camera),
  resize: async (width, height) => (await ready).resize(width, height),
  // the window's camera now: 4×4 camera-to-world in the data's frame (as `pose` above)
  pose: async () => { const v = await ready; return poseToDataFrame(v.camera.pose(), v.scene.data_from_world); },
  drag: async (dx, dy) => (await ready).drag(dx, dy),
};

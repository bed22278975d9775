// Rays, sample depths, the scene model's warp and occupancy lookups: the page's copy of
// viewer/rays.py, export/format/scene_model.py and export/format/occupancy.py, in the same float32
// order (Math.fround after each numpy float32 operation), so the page evaluates the same samples
// at the same points as `nerf-view --headless` (parity: tests/viewer/test_web.py).

const f = Math.fround;

// Rays through every pixel of an H×W image: origins, directions [H·W·3] float32; directions
// R·((u − cx)/fx, (v − cy)/fy, 1) in float64, then rounded (viewer/rays.py get_rays). K: 3×3 rows,
// pixel centres at integers; c2w: 4×4 rows, OpenCV axes.
export function cameraRays(H, W, K, c2w) {
  const n = H * W;
  const origins = new Float32Array(3 * n);
  const directions = new Float32Array(3 * n);
  const [fx, cx, fy, cy] = [K[0][0], K[0][2], K[1][1], K[1][2]];
  for (let v = 0, r = 0; v < H; v++) {
    const y = (v - cy) / fy;
    for (let u = 0; u < W; u++, r++) {
      const x = (u - cx) / fx;
      for (let a = 0; a < 3; a++) {
        directions[3 * r + a] = c2w[a][0] * x + c2w[a][1] * y + c2w[a][2];
        origins[3 * r + a] = c2w[a][3];
      }
    }
  }
  return { origins, directions };
}

// t_i = i · bin + near in float32 (SceneModel.sample_depths); an unbounded scene's uniform in
// s = g(t) (t up to 1, 2 − 1/t beyond) in float64, then t = g⁻¹(s) rounded.
export function sampleDepths(n, near, far, model = { kind: "object" }) {
  const depths = new Float32Array(n);
  if (model.kind === "unbounded") {
    const g = (t) => (t <= 1.0 ? t : 2.0 - 1.0 / t);
    const sNear = g(near), bin = (g(far) - sNear) / n;
    for (let i = 0; i < n; i++) {
      const s = sNear + i * bin;
      depths[i] = f(s <= 1.0 ? s : 1.0 / (2.0 - s));
    }
    return depths;
  }
  const bin = f((far - near) / n);
  for (let i = 0; i < n; i++) depths[i] = f(f(i * bin) + f(near));
  return depths;
}

// mip-NeRF 360's contraction with the L∞ norm (export/format/scene_model.py contract): the
// factor a float32 point is multiplied by in float64, at its L∞ norm r.
function contractionScale(r) {
  if (r <= 1.0) return 1.0;
  return (2.0 - 1.0 / r) / r;
}

const MIN_FORWARD_DZ = 1e-6;

// The scene model's warp of the rays (SceneModel.warp_rays): {origins, directions} to sample and
// the world directions the network sees. model: {kind, ndc_scale, near_plane}.
export function warpRays(model, origins, directions) {
  if (model.kind !== "forward") return { origins, directions, seen: directions };
  const n = origins.length / 3;
  const wo = new Float32Array(3 * n);
  const wd = new Float32Array(3 * n);
  const [ax, ay] = model.ndc_scale;
  const near = model.near_plane;
  for (let r = 0; r < n; r++) {
    const [o0, o1, o2] = [origins[3 * r], origins[3 * r + 1], origins[3 * r + 2]];
    const [d0, d1] = [directions[3 * r], directions[3 * r + 1]];
    const dz = Math.max(directions[3 * r + 2], MIN_FORWARD_DZ);
    const shift = (near - o2) / dz;
    const ox = o0 + shift * d0;
    const oy = o1 + shift * d1;
    wo[3 * r] = (ax * ox) / near;
    wo[3 * r + 1] = (ay * oy) / near;
    wo[3 * r + 2] = -1.0;
    wd[3 * r] = ax * (d0 / dz - ox / near);
    wd[3 * r + 1] = ay * (d1 / dz - oy / near);
    wd[3 * r + 2] = 2.0;
  }
  return { origins: wo, directions: wd, seen: directions };
}

// The occupancy grid of the metadata ({resolution, center, radius, bits: base64 of packbits}).
export class OccupancyGrid {
  constructor(entry) {
    this.G = entry.resolution;
    this.center = Float32Array.from(entry.center);
    const r = Array.isArray(entry.radius) ? entry.radius : [entry.radius, entry.radius, entry.radius];
    this.radius = Float32Array.from(r);
    const text = atob(entry.bits);
    this.bits = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i++) this.bits[i] = text.charCodeAt(i);
    this.half = f(0.5 * this.G);
    let set = 0;
    for (let i = 0; i < this.G ** 3; i++) set += this.cell(i);
    this.fraction = set / this.G ** 3;
  }

  cell(flat) {
    return (this.bits[flat >> 3] >> (7 - (flat & 7))) & 1;  // np.packbits: big-endian bits
  }

  // occupied(x, y, z) of float32 coordinates (OccupancyGrid.occupied_columns' arithmetic);
  // unrolled, no arrays: it runs once per candidate sample
  occupied(x, y, z) {
    const G = this.G, c = this.center, r = this.radius, half = this.half;
    let u = f(f(x - c[0]) / r[0]);
    if (!(Math.abs(u) <= 1.0)) return false;
    const i = Math.min(Math.max(Math.trunc(f(f(u + 1.0) * half)), 0), G - 1);
    u = f(f(y - c[1]) / r[1]);
    if (!(Math.abs(u) <= 1.0)) return false;
    const j = Math.min(Math.max(Math.trunc(f(f(u + 1.0) * half)), 0), G - 1);
    u = f(f(z - c[2]) / r[2]);
    if (!(Math.abs(u) <= 1.0)) return false;
    const k = Math.min(Math.max(Math.trunc(f(f(u + 1.0) * half)), 0), G - 1);
    const flat = (i * G + j) * G + k;
    return ((this.bits[flat >> 3] >> (7 - (flat & 7))) & 1) === 1;
  }
}

// The samples of rays first..first+count that the network evaluates: every sample (no grid) or
// those in occupied cells; an unbounded scene's points contracted first (contracted = true).
// Returns {points, dirs [k·3], slot [k] (ray·N + sample index)}.
export function chunkSamples(rays, first, count, depths, grid, contracted = false) {
  const N = depths.length;
  const { origins, directions, seen } = rays;
  let capacity = grid ? 1024 : count * N;
  let points = new Float32Array(3 * capacity);
  let dirs = new Float32Array(3 * capacity);
  let slot = new Int32Array(capacity);
  let k = 0;
  for (let r = first; r < first + count; r++) {
    const [o0, o1, o2] = [origins[3 * r], origins[3 * r + 1], origins[3 * r + 2]];
    const [d0, d1, d2] = [directions[3 * r], directions[3 * r + 1], directions[3 * r + 2]];
    for (let i = 0; i < N; i++) {
      const t = depths[i];
      let x = f(o0 + f(t * d0)), y = f(o1 + f(t * d1)), z = f(o2 + f(t * d2));
      if (contracted) {
        const scale = contractionScale(Math.max(Math.abs(x), Math.abs(y), Math.abs(z)));
        x = f(x * scale); y = f(y * scale); z = f(z * scale);
      }
      if (grid && !grid.occupied(x, y, z)) continue;
      if (k === capacity) {
        capacity *= 2;
        points = grow(points, 3 * capacity);
        dirs = grow(dirs, 3 * capacity);
        slot = grow(slot, capacity);
      }
      points[3 * k] = x; points[3 * k + 1] = y; points[3 * k + 2] = z;
      dirs[3 * k] = seen[3 * r]; dirs[3 * k + 1] = seen[3 * r + 1]; dirs[3 * k + 2] = seen[3 * r + 2];
      slot[k] = (r - first) * N + i;
      k++;
    }
  }
  return { points: points.subarray(0, 3 * k), dirs: dirs.subarray(0, 3 * k), slot: slot.subarray(0, k), count: k };
}

function grow(array, size) {
  const bigger = new array.constructor(size);
  bigger.set(array);
  return bigger;
}

// 4×4 helpers (rows of numbers)
export function matmul(a, b) {
  return a.map((row) => b[0].map((_, j) => row.reduce((s, v, k) => s + v * b[k][j], 0)));
}

export function invertSimilarity(T) {
  // T = [s·R | t]: inverse [R^T / s | −R^T t / s]
  const s2 = T[0][0] ** 2 + T[1][0] ** 2 + T[2][0] ** 2;
  const inv = [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]];
  for (let i = 0; i < 3; i++) {
    for (let j = 0; j < 3; j++) inv[i][j] = T[j][i] / s2;
    inv[i][3] = -(inv[i][0] * T[0][3] + inv[i][1] * T[1][3] + inv[i][2] * T[2][3]);
  }
  return inv;
}

// A camera-to-world pose between the model's frame and the data file's (conventions.py
// pose_to_data_frame / pose_from_data_frame): the centre maps as a point, the axes turn with
// the similarity's rotation (its scale removed).
export function poseToDataFrame(pose, T) {
  const scale = Math.cbrt(det3(T));
  const out = pose.map((row) => row.slice());
  for (let i = 0; i < 3; i++) {
    for (let j = 0; j < 3; j++) {
      out[i][j] = (T[i][0] * pose[0][j] + T[i][1] * pose[1][j] + T[i][2] * pose[2][j]) / scale;
    }
    out[i][3] = T[i][0] * pose[0][3] + T[i][1] * pose[1][3] + T[i][2] * pose[2][3] + T[i][3];
  }
  return out;
}

export function poseFromDataFrame(pose, T) {
  return poseToDataFrame(pose, invertSimilarity(T));
}

function det3(T) {
  return T[0][0] * (T[1][1] * T[2][2] - T[1][2] * T[2][1])
    - T[0][1] * (T[1][0] * T[2][2] - T[1][2] * T[2][0])
    + T[0][2] * (T[1][0] * T[2][1] - T[1][1] * T[2][0]);
}

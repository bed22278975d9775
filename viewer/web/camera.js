// The orbit camera: the page's copy of viewer/camera.py OrbitCamera (same spherical
// coordinates about `up`, same rotate / pan / zoom rules and limits), pose rows OpenCV c2w.

const MAX_ELEVATION = 89.0;
const rad = (d) => (d * Math.PI) / 180;
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const scale = (a, s) => a.map((v) => v * s);
const add = (a, b) => a.map((v, i) => v + b[i]);
const unit = (a) => scale(a, 1 / Math.hypot(...a));
const clip = (v, lo, hi) => Math.min(Math.max(v, lo), hi);
const wrapped = (d) => d - 360 * Math.ceil((d - 180) / 360);

export function lookAt(eye, target, up) {
  const forward = unit(add(target, scale(eye, -1)));
  const right = unit(cross(forward, up));
  const down = cross(forward, right);
  return [0, 1, 2].map((i) => [right[i], down[i], forward[i], eye[i]]).concat([[0, 0, 0, 1]]);
}

export class OrbitCamera {
  // options: {target, radius, azimuth, elevation, up, min_radius, max_radius, max_swing,
  //           rotate_speed, pan_speed, zoom_factor} as `nerf-view --web` writes them
  constructor(o) {
    this.target = o.target;
    this.up = unit(o.up);
    const reference = Math.abs(this.up[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
    this.e1 = unit(add(reference, scale(this.up, -dot(reference, this.up))));
    this.e2 = cross(this.up, this.e1);
    this.rotateSpeed = o.rotate_speed ?? 0.25;
    this.panSpeed = o.pan_speed ?? 0.002;
    this.zoomFactor = o.zoom_factor ?? 1.1;
    this.minRadius = o.min_radius ?? o.radius / 100;
    this.maxRadius = o.max_radius ?? o.radius * 100;
    this.maxSwing = o.max_swing ?? null;
    this.initial = [o.radius, o.azimuth, o.elevation];
    this.reset();
  }

  reset() {
    const [radius, azimuth, elevation] = this.initial;
    this.radius = clip(radius, this.minRadius, this.maxRadius);
    this.azimuth = azimuth;
    this.elevation = clip(elevation, -MAX_ELEVATION, MAX_ELEVATION);
    this.pan = [0, 0, 0];
  }

  lookAtPoint() { return add(this.target, this.pan); }

  eye() {
    const az = rad(this.azimuth), el = rad(this.elevation);
    const horizontal = add(scale(this.e1, Math.cos(az)), scale(this.e2, Math.sin(az)));
    const direction = add(scale(horizontal, Math.cos(el)), scale(this.up, Math.sin(el)));
    return add(this.lookAtPoint(), scale(direction, this.radius));
  }

  pose() { return lookAt(this.eye(), this.lookAtPoint(), this.up); }

  rotate(dx, dy) {
    let azimuth = this.azimuth - dx * this.rotateSpeed;
    let elevation = this.elevation + dy * this.rotateSpeed;
    if (this.maxSwing !== null) {
      const [, azimuth0, elevation0] = this.initial;
      const turned = wrapped(this.azimuth - azimuth0) - dx * this.rotateSpeed;
      azimuth = azimuth0 + clip(turned, -this.maxSwing, this.maxSwing);
      elevation = clip(elevation, elevation0 - this.maxSwing, elevation0 + this.maxSwing);
    }
    this.azimuth = wrapped(azimuth);
    this.elevation = clip(elevation, -MAX_ELEVATION, MAX_ELEVATION);
  }

  panBy(dx, dy) {
    const c2w = this.pose();
    const right = [c2w[0][0], c2w[1][0], c2w[2][0]], down = [c2w[0][1], c2w[1][1], c2w[2][1]];
    const s = this.panSpeed * this.radius;
    this.pan = add(this.pan, scale(add(scale(right, dx), scale(down, dy)), -s));
  }

  zoom(steps) {
    this.radius = clip(this.radius * this.zoomFactor ** -steps, this.minRadius, this.maxRadius);
  }
}

"""A pure orbit camera: mouse/scroll deltas in, camera-to-world pose out (no GL, no glfw).

The window maps input events to these methods (torch-ngp `OrbitCamera`, moderngl-window
`scene/camera.py`); rendering code only ever asks for `pose()`.

Spherical coordinates are taken about `up`: the camera sits at
    look_at + radius · (cos(el)·(cos(az)·e1 + sin(az)·e2) + sin(el)·up),
with look_at = target + pan_offset and (e1, e2, up) a right-handed orthonormal frame (for
up = +z: e1 = +x, e2 = +y, so azimuth 0 is on the +x side and grows counter-clockwise seen from
above). The pose uses OpenCV axes: z forward (towards look_at), x right = forward × up,
y down = forward × right.
"""

from __future__ import annotations

import math

import numpy as np

MAX_ELEVATION = 89.0  # degrees: stay off the pole, where forward ∥ up and "right" is undefined


def _unit(vector, name: str) -> np.ndarray:
    vector = np.asarray(vector, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(vector)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {vector.tolist()}")
    return vector / norm


def _horizontal_frame(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(e1, e2) with (e1, e2, up) right-handed orthonormal; e1 = world x projected off `up`
    (world y if up is nearly ±x)."""
    reference = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = reference - np.dot(reference, up) * up
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def _wrapped(degrees: float) -> float:
    """An angle in (−180, 180]."""
    return degrees - 360.0 * math.ceil((degrees - 180.0) / 360.0)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world [4, 4] float64 at `eye` looking at `target`, OpenCV axes, no roll about
    `up` (x right = forward × up, y down = forward × right, z forward)."""
    eye = np.asarray(eye, dtype=np.float64).reshape(3)
    forward = _unit(np.asarray(target, dtype=np.float64) - eye, "target - eye")
    right = np.cross(forward, _unit(up, "up"))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("cannot look straight along the up vector")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w


class OrbitCamera:
    """Orbit around a target: rotate (azimuth/elevation), pan (moves the look-at point), zoom.

    target: [3] scene centre the camera orbits; radius: distance from the look-at point;
    azimuth, elevation: degrees (elevation clamped to ±89°); up: world up (default +z).
    rotate_speed: degrees per pixel dragged. pan_speed: world units per pixel per unit radius
    (1/fx makes a drag move the look-at point exactly with the mouse). zoom_factor: radius ratio
    per scroll step. min_radius / max_radius: clamps for zoom (default radius/100, radius·100).
    max_swing: degrees the azimuth and the elevation may move from the values given (None:
    free): a forward-facing capture is only seen from near its cameras.
    The values given here are what `reset()` returns to.
    """

    def __init__(self, target=(0.0, 0.0, 0.0), radius: float = 4.0, azimuth: float = 0.0,
                 elevation: float = 30.0, up=(0.0, 0.0, 1.0), *, rotate_speed: float = 0.25,
                 pan_speed: float = 0.002, zoom_factor: float = 1.1,
                 min_radius: float | None = None, max_radius: float | None = None,
                 max_swing: float | None = None):
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be a positive number, got {radius}")
        if not zoom_factor > 1.0:
            raise ValueError(f"zoom_factor must be > 1, got {zoom_factor}")
        self.target = np.asarray(target, dtype=np.float64).reshape(3).copy()
        self.up = _unit(up, "up")
        self._e1, self._e2 = _horizontal_frame(self.up)
        self.rotate_speed = float(rotate_speed)
        self.pan_speed = float(pan_speed)
        self.zoom_factor = float(zoom_factor)
        self.min_radius = radius / 100.0 if min_radius is None else float(min_radius)
        self.max_radius = radius * 100.0 if max_radius is None else float(max_radius)
        if not 0 < self.min_radius <= self.max_radius:
            raise ValueError(f"need 0 < min_radius <= max_radius, got "
                             f"{self.min_radius}, {self.max_radius}")
        if max_swing is not None and not max_swing > 0:
            raise ValueError(f"max_swing must be > 0 degrees, got {max_swing}")
        self.max_swing = None if max_swing is None else float(max_swing)
        self._initial = (float(radius), float(azimuth), float(elevation))
        self.reset()

    @classmethod
    def from_pose(cls, c2w, target, up=(0.0, 0.0, 1.0), **options) -> "OrbitCamera":
        """An orbit camera at the centre of pose `c2w` ([4, 4] or [3, 4]) looking at `target`;
        `reset()` returns here (e.g. the first training pose).

        Only the camera centre is taken from the pose: an orbit camera always aims at its target
        with no roll about `up`, so a pose that looks elsewhere, or is rolled, comes back
        re-aimed; a look-at pose comes back unchanged (elevation beyond ±89° is clamped).
        """
        centre = np.asarray(c2w, dtype=np.float64)[:3, 3]
        target = np.asarray(target, dtype=np.float64).reshape(3)
        offset = centre - target
        radius = float(np.linalg.norm(offset))
        if radius < 1e-12:
            raise ValueError("the pose's camera centre coincides with the target")
        up_unit = _unit(up, "up")
        e1, e2 = _horizontal_frame(up_unit)
        direction = offset / radius
        elevation = math.degrees(math.asin(float(np.clip(np.dot(direction, up_unit), -1, 1))))
        azimuth = math.degrees(math.atan2(float(np.dot(direction, e2)), float(np.dot(direction, e1))))
        return cls(target, radius, azimuth, elevation, up_unit, **options)

    # --- state -------------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the radius, azimuth and elevation given at construction; pan cleared."""
        radius, azimuth, elevation = self._initial
        self.radius = float(np.clip(radius, self.min_radius, self.max_radius))
        self.azimuth = azimuth
        self.elevation = float(np.clip(elevation, -MAX_ELEVATION, MAX_ELEVATION))
        self.pan_offset = np.zeros(3)

    @property
    def look_at_point(self) -> np.ndarray:
        """[3] the point the camera aims at: target + pan_offset."""
        return self.target + self.pan_offset

    def eye(self) -> np.ndarray:
        """[3] camera centre in world coordinates."""
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        direction = (math.cos(el) * (math.cos(az) * self._e1 + math.sin(az) * self._e2)
                     + math.sin(el) * self.up)
        return self.look_at_point + self.radius * direction

    def pose(self) -> np.ndarray:
        """Camera-to-world [4, 4] float64, OpenCV axes, looking at look_at_point."""
        return look_at(self.eye(), self.look_at_point, self.up)

    # --- input -------------------------------------------------------------------------------
    def rotate(self, dx_pixels: float, dy_pixels: float) -> None:
        """Drag the scene: dx > 0 (mouse right) lowers azimuth, so the camera moves to its left
        and the scene turns right with the mouse; dy > 0 (mouse down, window y grows downwards)
        raises elevation, so the camera rises and the scene tips down with the mouse.
        Azimuth is kept in (−180, 180]; elevation is clamped to ±89°, and both to ±max_swing
        about their initial values when it is set."""
        azimuth = self.azimuth - dx_pixels * self.rotate_speed
        elevation = self.elevation + dy_pixels * self.rotate_speed
        if self.max_swing is not None:  # the turn so far (within ±max_swing) plus this one
            _, azimuth0, elevation0 = self._initial
            turned = _wrapped(self.azimuth - azimuth0) - dx_pixels * self.rotate_speed
            azimuth = azimuth0 + float(np.clip(turned, -self.max_swing, self.max_swing))
            elevation = float(np.clip(elevation, elevation0 - self.max_swing,
                                      elevation0 + self.max_swing))
        self.azimuth = _wrapped(azimuth)
        self.elevation = float(np.clip(elevation, -MAX_ELEVATION, MAX_ELEVATION))

    def pan(self, dx_pixels: float, dy_pixels: float) -> None:
        """Drag the scene sideways: the look-at point (and camera) move against the mouse in the
        image plane, by pan_speed · radius world units per pixel, so the scene follows it."""
        c2w = self.pose()
        right, down = c2w[:3, 0], c2w[:3, 1]
        scale = self.pan_speed * self.radius
        self.pan_offset = self.pan_offset - scale * (dx_pixels * right + dy_pixels * down)

    def zoom(self, scroll_steps: float) -> None:
        """scroll_steps > 0 zooms in: radius /= zoom_factor ** steps, clamped to
        [min_radius, max_radius]."""
        radius = self.radius * self.zoom_factor ** (-float(scroll_steps))
        self.radius = float(np.clip(radius, self.min_radius, self.max_radius))

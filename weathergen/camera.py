"""Pinhole camera: intrinsics, resizing, pixel rays and ray distance from depth.

Units: focal lengths and principal point in pixels, ``focal_length_mm`` in millimetres,
exposure in seconds, focus distance in metres.
"""

from __future__ import annotations

import functools
import json
from dataclasses import asdict, dataclass, replace

import numpy as np

RAY_CACHE_CAMERAS = 2  # intrinsics whose ray length factor (H x W float32, a plane each) is kept


@dataclass(frozen=True)
class Camera:
    """Intrinsics of a rectified pinhole camera plus the optics that rain and drops need.

    ``fx, fy, cx, cy`` are pixels at ``width x height``. ``focal_length_mm`` and ``f_number``
    describe the lens for depth of field (circle of confusion); the pixel pitch is implied by
    ``focal_length_mm / fx`` so it stays consistent when the image is resized. ``height_m``
    is the camera's height above the road (used by flat-road priors and the demo scenes).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    focal_length_mm: float = 6.0
    f_number: float = 6.0
    exposure_s: float = 0.002
    focus_m: float = 6.0
    height_m: float = 1.65

    @property
    def K(self) -> np.ndarray:
        """3 x 3 intrinsic matrix (pixels)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.width, self.height)

    def pixel_pitch_mm(self) -> tuple[float, float]:
        """Pixel pitch (x, y) in millimetres implied by the focal length and intrinsics."""
        return (self.focal_length_mm / self.fx, self.focal_length_mm / self.fy)

    def resized(self, width: int, height: int) -> Camera:
        """The same camera after resizing the image to ``width x height`` pixels.

        Pixel centres map as u' = (u + 0.5) * sx - 0.5, which is what ``cv2.resize`` does.
        """
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised image coordinates x = (u - cx)/fx (1 x W) and y = (v - cy)/fy (H x 1)."""
        x = (np.arange(self.width, dtype=np.float64) - self.cx) / self.fx
        y = (np.arange(self.height, dtype=np.float64) - self.cy) / self.fy
        return x[None, :], y[:, None]

    def ray_length_factor(self) -> np.ndarray:
        """sqrt(1 + x^2 + y^2) per pixel (H x W, float32): ray distance per metre of z-depth.

        Read-only and shared: computed once per intrinsics and size (the last
        :data:`RAY_CACHE_CAMERAS` kept), which every frame of a dataset at one size shares
        (the optics and the camera's height do not enter)."""
        return _ray_length_factor(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    def ray_distance(self, depth_z: np.ndarray) -> np.ndarray:
        """Distance along each viewing ray (metres) from a z-depth map (metres).

        l = z * sqrt(f^2 + (u - cx)^2 + (v - cy)^2) / f, written per axis for fx != fy.
        Non-finite or non-positive depth (sky, no measurement) is returned as +inf (far).
        """
        depth_z = np.asarray(depth_z, dtype=np.float32)
        if depth_z.shape != (self.height, self.width):
            raise ValueError(
                f"depth map is {depth_z.shape}, camera is {self.height} x {self.width}"
            )
        far = ~np.isfinite(depth_z) | (depth_z <= 0)
        dist = depth_z * self.ray_length_factor()
        dist[far] = np.inf
        return dist

    def circle_of_confusion_px(self, distance_m: np.ndarray | float) -> np.ndarray:
        """Thin-lens blur-circle diameter in pixels for objects at ``distance_m`` metres.

        c = |z - z_f| f^2 / (z (z_f - f) N) on the sensor, divided by the pixel pitch.
        """
        f = self.focal_length_mm * 1e-3
        z = np.maximum(np.asarray(distance_m, dtype=np.float64), f * 1.001)
        c_m = np.abs(z - self.focus_m) * f * f / (z * (self.focus_m - f) * self.f_number)
        pitch_m = self.focal_length_mm * 1e-3 / np.sqrt(self.fx * self.fy)
        return c_m / pitch_m

    def with_optics(self, f_number: float, focus_m: float) -> Camera:
        """The same camera with the lens set to f-number ``f_number``, focused at ``focus_m`` m."""
        return replace(self, f_number=float(f_number), focus_m=float(focus_m))

    def sensor_width_mm(self) -> float:
        """Width of the sensor (mm) the image covers: width x focal length / fx (the same at
        every size the image is resized to)."""
        return self.width * self.focal_length_mm / self.fx

    def hyperfocal_m(self, coc_m: float, f_number: float | None = None) -> float:
        """Hyperfocal distance H = f^2 / (N c) + f (metres) for an acceptable circle of
        confusion ``coc_m`` (metres, on the sensor) at f-number ``f_number`` (default: the
        camera's). Focused at H, everything from H / 2 to infinity is sharp to within c."""
        f = self.focal_length_mm * 1e-3
        n = self.f_number if f_number is None else float(f_number)
        return float(f * f / (n * float(coc_m)) + f)

    def to_json(self) -> str:
        """JSON text of every field (stored as a shard attribute)."""
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Camera:
        """Inverse of :meth:`to_json`."""
        return cls(**json.loads(text))

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project N x 3 camera-frame points (metres) to pixel (u, v) and depth z."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[:, 0] / z + self.cx
            v = self.fy * p[:, 1] / z + self.cy
        return u, v, z


def kitti_like(width: int = 1242, height: int = 375) -> Camera:
    """A KITTI-like camera (P_rect_02 of 2011_09_26) at ``width x height``; used by demo data."""
    cam = Camera(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854, width=1242, height=375)
    return cam if (width, height) == (1242, 375) else cam.resized(width, height)


@functools.lru_cache(maxsize=RAY_CACHE_CAMERAS)
def _ray_length_factor(
    fx: float, fy: float, cx: float, cy: float, width: int, height: int
) -> np.ndarray:
    """:meth:`Camera.ray_length_factor`, computed (read-only) once per intrinsics and size."""
    x, y = Camera(fx, fy, cx, cy, width, height).rays()
    factor = np.sqrt(1.0 + x * x + y * y).astype(np.float32)
    factor.setflags(write=False)
    return factor

"""Built-in procedural road scenes with exact metric depth and TuSimple-format lane labels.

A pinhole camera ``height_m`` above a flat road looks down the road. Every surface is analytic,
so depth is exact: the road plane z = f_y h / (v - c_y), building facades as vertical planes
parallel to the road, vehicles as fronto-parallel boxes, and the sky at infinity. Lane boundaries
are painted 3.7 m apart with a gentle curvature x(z) = x_k + c z^2 and labelled the TuSimple way
(x per h_sample row, -2 = no point) at the output scale. Nothing is downloaded: the whole
pipeline, tests and examples run on these scenes.

With ``drive_frames`` set, consecutive frames form procedural drives instead of independent
scenes: frame i is frame i mod ``drive_frames`` of drive i // ``drive_frames``, one scene per
drive seen from a camera that has travelled ``speed_m_s`` x t metres down the road at
t = frame / ``fps`` s (facades, windows and lane dashes pass by; the other vehicles drive a
little slower than the camera, so they come closer). These are the sequences of
``weathergen synth --sequences`` on the demo data.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import cv2
import numpy as np

from weathergen.camera import Camera
from weathergen.datasets.base import DatasetError, Frame, SequenceRef

LANE_WIDTH_M = 3.7
DEFAULT_FRAMES = {"train": 200, "test": 50}
TUSIMPLE_ROWS = np.arange(160, 720, 10)  # TuSimple h_samples at 720 rows
MAX_LANES = 6
DRIVE_FPS = 10.0  # frames per second of a demo drive (KITTI raw's rate)
DRIVE_SPEED_M_S = 10.0  # the camera's speed along a demo drive (36 km/h)
TRAFFIC_SHARE = 0.7  # the other vehicles' speed as a share of the camera's


def demo_camera(width: int, height: int, height_m: float = 1.5, horizon: float = 0.42) -> Camera:
    """The demo camera: square pixels, 70 degree horizontal field of view."""
    f = 0.5 * width / np.tan(np.radians(35.0))
    return Camera(
        fx=f,
        fy=f,
        cx=width / 2 - 0.5,
        cy=horizon * height,
        width=width,
        height=height,
        height_m=height_m,
    )


def _noise(rng: np.random.Generator, shape: tuple[int, int], scale: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] with features about ``scale`` pixels across."""
    h, w = shape
    small = rng.uniform(-1, 1, (max(2, h // scale + 2), max(2, w // scale + 2))).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)[:h, :w]


@dataclass
class _Canvas:
    """A scene being drawn: ``img`` float32 H x W x 3 RGB (0..1) and ``depth`` float32 H x W
    z-depth (m, +inf where nothing is yet) as ``camera`` sees them, with its rays ``xn``
    (1 x W) and ``yn`` (H x 1): x / z and y / z of each column and row."""

    camera: Camera
    img: np.ndarray
    depth: np.ndarray
    xn: np.ndarray
    yn: np.ndarray

    def paint(self, mask: np.ndarray, z: np.ndarray, colour: np.ndarray) -> None:
        """``colour`` (one RGB, or H x W x 3) where ``mask`` holds and ``z`` (m) is nearer
        than what is drawn there; the depth becomes ``z`` there."""
        nearer = mask & (z < self.depth)
        self.depth[nearer] = z[nearer]
        self.img[nearer] = colour[nearer] if colour.ndim == 3 else colour


def _sky(canvas: _Canvas, rng: np.random.Generator) -> None:
    """The sky over the whole image: a gradient down to the horizon plus soft clouds."""
    camera, img = canvas.camera, canvas.img
    h, w = camera.height, camera.width
    sky_top = np.array(rng.uniform([0.35, 0.5, 0.75], [0.55, 0.65, 0.95]), np.float32)
    sky_bot = np.array(rng.uniform([0.75, 0.8, 0.85], [0.9, 0.9, 0.95]), np.float32)
    g = np.clip((np.arange(h, dtype=np.float32) / max(camera.cy, 1.0))[:, None, None], 0, 1)
    img[:] = sky_top * (1 - g) + sky_bot * g
    img += 0.06 * _noise(rng, (h, w), max(8, w // 10))[..., None]


def _road(canvas: _Canvas, rng: np.random.Generator, travel_m: float) -> tuple[np.ndarray, float]:
    """The road plane with its shoulders and lane markings (solid at the edges, dashes 4 m in
    12 that pass by as the camera travels ``travel_m``); returns the lane boundaries' x (m,
    left to right, at z = 0) and the road's curvature c (1/m, x(z) = x_k + c z^2)."""
    camera, xn, yn = canvas.camera, canvas.xn, canvas.yn
    h, w = camera.height, camera.width
    with np.errstate(divide="ignore"):
        z_col = np.where(yn > 1e-4, camera.height_m / np.maximum(yn, 1e-6), np.inf)
    z_col = z_col.astype(np.float32)
    z_road = np.broadcast_to(z_col, (h, w))
    road = np.broadcast_to(np.isfinite(z_col) & (z_col < 400), (h, w))
    grey = rng.uniform(0.28, 0.42)
    tex = 0.05 * _noise(rng, (h, w), 3) + 0.03 * _noise(rng, (h, w), 40)
    road_col = np.repeat((grey + tex)[..., None], 3, axis=2)
    curve = rng.uniform(-6e-4, 6e-4)
    offset = rng.uniform(-0.6, 0.6)
    n_lanes = int(rng.integers(2, 4))
    left = -LANE_WIDTH_M * (n_lanes // 2) - LANE_WIDTH_M / 2 + offset
    bounds = left + LANE_WIDTH_M * np.arange(n_lanes + 1)
    z_fin = np.where(np.isfinite(z_col) & (z_col < 400), z_col, np.float32(1e6))
    lane_x = xn * z_fin - np.float32(curve) * z_fin**2
    dash = np.broadcast_to(np.fmod(z_fin + np.float32(travel_m), np.float32(12.0)) < 4.0, (h, w))
    shoulder = (lane_x < bounds[0] - 1.0) | (lane_x > bounds[-1] + 1.0)
    road_col[shoulder] = np.array([0.33, 0.36, 0.25]) + 0.08 * tex[shoulder][:, None] * 4
    for k, xb in enumerate(bounds):
        solid = k in (0, n_lanes)
        dashed = True if solid else dash
        mark = road & dashed & (np.abs(lane_x - xb) < 0.08)
        road_col[mark] = (0.92, 0.9, 0.8) if solid or rng.random() < 2 else (0.9, 0.8, 0.3)
    canvas.paint(road, z_road, road_col.astype(np.float32))
    return bounds, curve


def _facade(
    canvas: _Canvas, rng: np.random.Generator, x_plane: float, travel_m: float, extent_m: float
) -> None:
    """One side's buildings: the vertical plane x = ``x_plane`` (m) parallel to the road, cut
    into segments along z up to 160 m + ``extent_m`` of random height and colour, with
    windows, seen from ``travel_m`` down the road."""
    camera, xn, yn = canvas.camera, canvas.xn, canvas.yn
    h, w, hc = camera.height, camera.width, camera.height_m
    side = 1.0 if x_plane > 0 else -1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        z_row = np.where(xn * side > 1e-4, np.float32(x_plane) / xn, np.inf)
    z_row = z_row.astype(np.float32)  # 1 x W: a wall parallel to the road
    seg_start: list[float] = []
    seg_end: list[float] = []
    seg_top: list[float] = []
    seg_col: list[np.ndarray] = []
    z0 = rng.uniform(2.0, 10.0)
    while z0 < 160 + extent_m:
        length = rng.uniform(8.0, 30.0)
        seg_start.append(z0)
        seg_end.append(z0 + length)
        seg_top.append(hc - rng.uniform(4.0, 22.0))
        seg_col.append(rng.uniform([0.35, 0.3, 0.25], [0.85, 0.75, 0.7]))
        z0 += length + rng.uniform(0.0, 12.0)
    starts, ends, tops = np.array(seg_start), np.array(seg_end), np.array(seg_top)
    cols = np.array(seg_col, np.float32)
    zw = np.where(np.isfinite(z_row), z_row, np.float32(1e9)) + np.float32(travel_m)
    which = np.clip(np.searchsorted(starts, zw, side="right") - 1, 0, len(starts) - 1)
    top = tops[which].astype(np.float32)
    y_at = yn * (zw - np.float32(travel_m))
    seg = (zw >= starts[which]) & (zw < ends[which]) & (y_at >= top) & (y_at <= hc)
    above = y_at - top
    win = ((zw - 3.0 * np.floor(zw / 3.0)) < 1.6) & ((above - 3.2 * np.floor(above / 3.2)) > 1.2)
    win &= y_at < hc - 1.0
    col = np.broadcast_to(cols[which], (h, w, 3)).copy()
    col[win] = col[win] * 0.35 + np.float32(0.1)
    col *= (0.85 + 0.15 * _noise(rng, (h, w), 6))[..., None]
    canvas.paint(seg, np.broadcast_to(z_row, (h, w)), col)


def _vehicles(
    canvas: _Canvas, rng: np.random.Generator, bounds: np.ndarray, curve: float, travel_m: float
) -> None:
    """One to five vehicles, fronto-parallel boxes with a windscreen and tail lights, in the
    lanes between ``bounds`` (m) of a road of curvature ``curve`` (1/m); they drive at
    TRAFFIC_SHARE of the camera's speed, so they are nearer after ``travel_m``."""
    camera, xn, yn, depth = canvas.camera, canvas.xn, canvas.yn, canvas.depth
    h, w, hc = camera.height, camera.width, camera.height_m
    for _ in range(int(rng.integers(1, 6))):
        lane = int(rng.integers(0, len(bounds) - 1))
        zc = float(rng.uniform(6.0, 70.0)) - (1.0 - TRAFFIC_SHARE) * travel_m
        xc = bounds[lane] + LANE_WIDTH_M / 2 + curve * zc**2 + rng.uniform(-0.3, 0.3)
        wid, hei = rng.uniform(1.6, 2.5), rng.uniform(1.3, 3.2)
        body = np.array(rng.uniform(0.05, 0.9, 3), np.float32)
        u0 = int(np.clip(np.floor(camera.cx + camera.fx * (xc - wid / 2) / zc), 0, w))
        u1 = int(np.clip(np.ceil(camera.cx + camera.fx * (xc + wid / 2) / zc) + 1, 0, w))
        v0 = int(np.clip(np.floor(camera.cy + camera.fy * (hc - hei) / zc), 0, h))
        v1 = int(np.clip(np.ceil(camera.cy + camera.fy * hc / zc) + 1, 0, h))
        if u1 <= u0 or v1 <= v0 or zc < 2.0:
            continue
        x_at, y_at = xn[:, u0:u1] * zc, yn[v0:v1] * zc
        box = (np.abs(x_at - xc) < wid / 2) & (y_at > hc - hei) & (y_at < hc - 0.15)
        col = np.broadcast_to(body, box.shape + (3,)).copy()
        glass = (y_at < hc - hei * 0.55) & (y_at > hc - hei * 0.9) & (np.abs(x_at - xc) < wid * 0.4)
        col[glass] = (0.12, 0.14, 0.17)
        light = (np.abs(np.abs(x_at - xc) - wid * 0.38) < 0.1) & (np.abs(y_at - (hc - 0.8)) < 0.08)
        col[light] = (0.85, 0.1, 0.08)
        win_depth = depth[v0:v1, u0:u1]
        nearer = box & (zc < win_depth)
        win_depth[nearer] = zc
        canvas.img[v0:v1, u0:u1][nearer] = col[nearer]


def _lane_labels(camera: Camera, bounds: np.ndarray, curve: float) -> tuple[np.ndarray, np.ndarray]:
    """TuSimple lane labels of the boundaries ``bounds`` (m) on a road of curvature ``curve``:
    (lanes int32 MAX_LANES x R, x per row, -2 = no point; h_samples int32 R, the TuSimple rows
    at this height)."""
    h, w, hc = camera.height, camera.width, camera.height_m
    rows = np.minimum(np.round(TUSIMPLE_ROWS * (h / 720.0)), h - 1).astype(np.int32)
    lanes = np.full((MAX_LANES, rows.size), -2, np.int32)
    zr = hc / np.maximum((rows - camera.cy) / camera.fy, 1e-6)
    ok_row = (rows > camera.cy + 2) & (zr < 120)
    for k, xb in enumerate(bounds[:MAX_LANES]):
        u = camera.cx + camera.fx * (xb + curve * zr**2) / zr
        ok = ok_row & (u >= 0) & (u < w)
        lanes[k, ok] = np.round(u[ok]).astype(np.int32)
    return lanes, rows


def render_scene(
    camera: Camera, rng: np.random.Generator, travel_m: float = 0.0, extent_m: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Render one scene: (RGB uint8, z-depth float32 m with +inf sky, lanes, h_samples).

    ``travel_m``: how far the camera has driven down the road into the scene; ``extent_m``:
    how much further than a still scene the facades reach (the drive's length; the same for
    every frame of a drive, so each frame draws the same scene). Both 0: a still scene."""
    h, w = camera.height, camera.width
    xn, yn = (r.astype(np.float32) for r in camera.rays())  # 1 x W and H x 1
    depth = np.full((h, w), np.inf, np.float32)
    canvas = _Canvas(camera, np.zeros((h, w, 3), np.float32), depth, xn, yn)
    _sky(canvas, rng)
    bounds, curve = _road(canvas, rng, travel_m)
    for side in (-1.0, 1.0):  # building facades on both sides of the road
        x_plane = side * (abs(bounds[0 if side < 0 else -1]) + rng.uniform(3.0, 9.0))
        _facade(canvas, rng, x_plane, travel_m, extent_m)
    _vehicles(canvas, rng, bounds, curve, travel_m)
    img = canvas.img + np.float32(0.012) * rng.standard_normal((h, w, 3), dtype=np.float32)
    image = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    lanes, rows = _lane_labels(camera, bounds, curve)
    return image, depth, lanes, rows


class DemoDataset:
    """Procedural scenes for split ``train`` or ``test`` (``n_frames`` each, deterministic)."""

    name = "demo"

    def __init__(
        self,
        split: str = "train",
        size: tuple[int, int] = (1024, 512),
        n_frames=None,
        drive_frames: int | None = None,
    ):
        if split not in DEFAULT_FRAMES:
            raise DatasetError(f"demo split {split!r}", "demo splits are 'train' and 'test'")
        self.split = split
        self.size = (int(size[0]), int(size[1]))
        self.n = int(n_frames) if n_frames is not None else DEFAULT_FRAMES[split]
        self.camera = demo_camera(*self.size)
        if drive_frames is not None and int(drive_frames) < 1:
            raise ValueError(f"drive_frames must be at least 1, got {drive_frames}")
        self.drive_frames = None if drive_frames is None else int(drive_frames)

    def __len__(self) -> int:
        return self.n

    def sources(self) -> list[str]:
        return [f"demo/{self.split}/{i:06d}" for i in range(self.n)]

    def sequence(self, index: int) -> SequenceRef:
        """Item ``index``'s drive and frame in it (``drive_frames`` frames a drive, 10 Hz);
        without ``drive_frames`` every frame is a still scene of its own, a sequence of one."""
        if self.drive_frames is None:
            return SequenceRef(f"demo/{self.split}/{index:06d}", 0, DRIVE_FPS)
        drive, frame = divmod(index, self.drive_frames)
        return SequenceRef(f"demo/{self.split}/drive{drive:04d}", frame, DRIVE_FPS)

    def load(self, index: int) -> Frame:
        if self.drive_frames is None:
            seed = zlib.crc32(f"demo/{self.split}".encode()) * 1_000_003 + index
            travel = extent = 0.0
        else:
            ref = self.sequence(index)
            drive = index // self.drive_frames
            seed = zlib.crc32(f"demo/{self.split}/drive".encode()) * 1_000_003 + drive
            travel = DRIVE_SPEED_M_S * ref.time_s
            extent = DRIVE_SPEED_M_S * self.drive_frames / DRIVE_FPS
        image, depth, lanes, rows = render_scene(
            self.camera, np.random.default_rng(seed), travel, extent
        )
        return Frame(
            image=image,
            depth=depth,
            camera=self.camera,
            source=self.sources()[index],
            split=self.split,
            lanes=lanes,
            h_samples=rows,
            extra={"depth_source": "scene"},  # the scene's exact geometry
        )

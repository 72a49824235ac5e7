"""Flat-road depth prior for images without calibration or depth (TuSimple, plain folders).

Model: a pinhole camera at height h (metres) above a flat road, optical axis parallel to the
road. A road point imaged at row v (pixels) below the horizon row v_h has z-depth
z = f_y h / (v - v_h) metres. The horizon is the row of the lanes' vanishing point
(:func:`vanishing_point`) or, without lanes, of the vanishing point of the image's
lane-like line segments (:func:`image_vanishing_point`). Upright things are handled by the
obstacle-aware prior of :mod:`weathergen.depth.stixels`.

TuSimple ships no calibration. Its default camera here is f = 1000 px at 1280 x 720
(:data:`TUSIMPLE_FOCAL_PX`, principal point at the image centre), a plausible value for its
dash-mounted cameras rather than a measured one; pass another focal length where known.
The camera height follows from lane spacing without the focal length: two lane lines
``W`` = 3.7 m apart (:data:`LANE_WIDTH_M`, a standard highway lane) are
w_px = W (v - v_h) / h pixels apart at row v, so h = W (v - v_h) / w_px.
"""

from __future__ import annotations

import cv2
import numpy as np

from weathergen.camera import Camera

TUSIMPLE_SIZE = (1280, 720)
TUSIMPLE_FOCAL_PX = 1000.0
LANE_WIDTH_M = 3.7
DEFAULT_CAMERA_HEIGHT_M = 1.65
CAMERA_HEIGHT_RANGE_M = (1.0, 3.0)
MISSING = -2
IMAGE_HORIZON_BAND = (0.2, 0.6)  # fractions of H where an image vanishing point is believed


def fit_lanes(lanes: np.ndarray, h_samples: np.ndarray) -> np.ndarray:
    """Least-squares lines x = a y + b (pixels) of every lane with at least 2 points.

    ``lanes`` is n_lanes x n_rows of x-coordinates (TuSimple format, -2 = no point) at the
    rows ``h_samples``; padding rows (y = -2) are ignored. Returns an m x 2 array of (a, b).
    """
    lanes = np.asarray(lanes, dtype=np.float64).reshape(-1, len(h_samples))
    ys = np.asarray(h_samples, dtype=np.float64)
    lines = []
    for xs in lanes:
        ok = (xs >= 0) & (ys >= 0)
        if ok.sum() < 2 or np.ptp(ys[ok]) == 0:
            continue
        a, b = np.polyfit(ys[ok], xs[ok], 1)
        lines.append((a, b))
    return np.array(lines, dtype=np.float64).reshape(-1, 2)


def vanishing_point(
    lanes: np.ndarray, h_samples: np.ndarray, min_slope_diff: float = 0.05
) -> tuple[float, float] | None:
    """Vanishing point (u, v) in pixels of TuSimple-format lanes, or None if undefined.

    Each lane with >= 2 points is fitted with x = a y + b (:func:`fit_lanes`); every pair of
    lines whose slopes differ by at least ``min_slope_diff`` (pixels per pixel) is intersected
    and the median of the intersections is returned (robust to one bent or mislabelled lane).
    """
    lines = fit_lanes(lanes, h_samples)
    if len(lines) < 2:
        return None
    i, j = np.triu_indices(len(lines), k=1)
    da = lines[i, 0] - lines[j, 0]
    ok = np.abs(da) >= min_slope_diff
    if not ok.any():
        return None
    v = (lines[j, 1] - lines[i, 1])[ok] / da[ok]
    u = lines[i, 0][ok] * v + lines[i, 1][ok]
    return float(np.median(u)), float(np.median(v))


def estimate_camera_height(
    lanes: np.ndarray,
    h_samples: np.ndarray,
    horizon_v: float,
    lane_width_m: float = LANE_WIDTH_M,
    default_m: float = DEFAULT_CAMERA_HEIGHT_M,
    bounds_m: tuple[float, float] = CAMERA_HEIGHT_RANGE_M,
    min_rows_below: float = 20.0,
    min_spacing_px: float = 4.0,
) -> float:
    """Camera height above the road (metres) from the spacing of adjacent lane lines.

    At every labelled row at least ``min_rows_below`` pixels below ``horizon_v`` the lane
    points are sorted by x; each adjacent pair (spacing w_px >= ``min_spacing_px``) gives
    h = lane_width_m (v - v_h) / w_px. The median is clamped to ``bounds_m``; with no usable
    pair the result is ``default_m`` (1.65 m, KITTI's camera height).
    """
    ys = np.asarray(h_samples, dtype=np.float64)
    xs = np.asarray(lanes, dtype=np.float64).reshape(-1, len(ys))
    below = ys - horizon_v
    rows = (ys >= 0) & (below >= min_rows_below)
    if xs.shape[0] < 2 or not rows.any():
        return float(default_m)
    pts = np.where(xs >= 0, xs, np.nan)[:, rows]
    pts = np.sort(pts, axis=0)
    spacing = np.diff(pts, axis=0)
    dist = np.broadcast_to(below[rows], spacing.shape)
    ok = np.isfinite(spacing) & (spacing >= min_spacing_px)
    if not ok.any():
        return float(default_m)
    h = float(np.median(lane_width_m * dist[ok] / spacing[ok]))
    return float(np.clip(h, *bounds_m))


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, cum[-1] / 2.0)])


def image_vanishing_point(
    image: np.ndarray,
    min_length: float = 0.04,
    angle_deg: tuple[float, float] = (15.0, 75.0),
    work_width_px: int = 640,
) -> tuple[float, float] | None:
    """Vanishing point (u, v) in pixels of the lane-like line segments of ``image``, or None.

    Line segments (OpenCV's LSD on the grey image scaled to ``work_width_px``) at least
    ``min_length`` of the width long, tilted ``angle_deg`` from the horizontal and centred
    below 0.3 H are kept: lane lines, road edges, kerbs. Every pair leaning opposite ways is
    intersected; intersections inside the image and above both segments vote with weight
    length x length, and the weighted median u and v are returned (None: fewer than 3 votes).
    """
    h0, w0 = image.shape[:2]
    scale = work_width_px / w0
    small = cv2.resize(
        image, (work_width_px, max(1, round(h0 * scale))), interpolation=cv2.INTER_AREA
    )
    gray = small if small.ndim == 2 else cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    found = cv2.createLineSegmentDetector().detect(gray)[0]
    if found is None:
        return None
    x1, y1, x2, y2 = found.reshape(-1, 4).astype(np.float64).T
    length = np.hypot(x2 - x1, y2 - y1)
    angle = np.degrees(np.arctan2(np.abs(y2 - y1), np.abs(x2 - x1)))
    keep = (
        (length >= min_length * w)
        & (angle >= angle_deg[0])
        & (angle <= angle_deg[1])
        & ((y1 + y2) / 2 > 0.3 * h)
    )
    x1, y1, x2, y2, length = x1[keep], y1[keep], x2[keep], y2[keep], length[keep]
    a, b = y2 - y1, x1 - x2  # the line a u + b v = c
    c = a * x1 + b * y1
    i, j = np.triu_indices(len(length), k=1)
    lean = np.sign((x2 - x1) * (y2 - y1))
    det = a[i] * b[j] - a[j] * b[i]
    pair = (lean[i] != lean[j]) & (np.abs(det) > 1e-9)
    i, j, det = i[pair], j[pair], det[pair]
    u = (c[i] * b[j] - c[j] * b[i]) / det
    v = (a[i] * c[j] - a[j] * c[i]) / det
    lowest = np.minimum(np.maximum(y1[i], y2[i]), np.maximum(y1[j], y2[j]))
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (lowest > v)
    if ok.sum() < 3:
        return None
    weight = (length[i] * length[j])[ok]
    u_med, v_med = _weighted_median(u[ok], weight), _weighted_median(v[ok], weight)
    return (u_med + 0.5) / scale - 0.5, (v_med + 0.5) * h0 / h - 0.5


def horizon_from_image(image: np.ndarray, default_v: float) -> tuple[float, bool]:
    """Horizon row (pixels) of ``image`` and whether it was found in the image.

    The row of :func:`image_vanishing_point` when it lies within ``IMAGE_HORIZON_BAND`` of
    the height, else ``default_v`` (e.g. the principal point's row: a level camera's horizon).
    """
    vp = image_vanishing_point(image)
    lo, hi = (f * image.shape[0] for f in IMAGE_HORIZON_BAND)
    if vp is None or not lo <= vp[1] <= hi:
        return float(default_v), False
    return vp[1], True


def road_depth_rows(
    fy_px: float, height_px: int, horizon_v: float, camera_height_m: float, max_depth_m: float
) -> np.ndarray:
    """Flat-road z-depth (float64 metres) of each of ``height_px`` rows.

    z = f_y h / (v - v_h) below the horizon row ``horizon_v``, capped at ``max_depth_m`` so
    that rows just below the horizon stay finite; +inf on and above it.
    """
    dv = np.arange(height_px, dtype=np.float64) - float(horizon_v)
    z = np.full(height_px, np.inf)
    below = dv > 0
    z[below] = np.minimum(fy_px * camera_height_m / dv[below], max_depth_m)
    return z


def flat_road_depth(
    camera: Camera, horizon_v: float, camera_height_m: float, max_depth_m: float = 200.0
) -> np.ndarray:
    """Z-depth map (float32 metres, H x W) of a flat road seen by ``camera``.

    Every column is :func:`road_depth_rows`: rows on and above the horizon are far (+inf),
    everything there is treated as sky. The prior ignores everything standing on the road: a
    vehicle's pixels get the depth of the road at their row, so its upper part reads too far
    (:func:`weathergen.depth.stixels.obstacle_aware_depth` does not).
    """
    z = road_depth_rows(camera.fy, camera.height, horizon_v, camera_height_m, max_depth_m)
    return np.repeat(z.astype(np.float32)[:, None], camera.width, axis=1)

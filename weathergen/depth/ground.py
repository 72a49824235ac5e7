"""Flat-road depth prior for images without calibration or depth (TuSimple, plain folders).

Model: a pinhole camera at height h (metres) above a flat road, optical axis parallel to the
road. A road point imaged at row v (pixels) below the horizon row v_h has z-depth
z = f_y h / (v - v_h) metres. The horizon is the row of the lanes' vanishing point.

TuSimple ships no calibration. Its default camera here is f = 1000 px at 1280 x 720
(:data:`TUSIMPLE_FOCAL_PX`, principal point at the image centre), a plausible value for its
dash-mounted cameras rather than a measured one; pass another focal length where known.
The camera height follows from lane spacing without the focal length: two lane lines
``W`` = 3.7 m apart (:data:`LANE_WIDTH_M`, a standard highway lane) are
w_px = W (v - v_h) / h pixels apart at row v, so h = W (v - v_h) / w_px.
"""

from __future__ import annotations

import numpy as np

from weathergen.camera import Camera

TUSIMPLE_SIZE = (1280, 720)
TUSIMPLE_FOCAL_PX = 1000.0
LANE_WIDTH_M = 3.7
DEFAULT_CAMERA_HEIGHT_M = 1.65
CAMERA_HEIGHT_RANGE_M = (1.0, 3.0)
MISSING = -2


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


def flat_road_depth(
    camera: Camera, horizon_v: float, camera_height_m: float, max_depth_m: float = 200.0
) -> np.ndarray:
    """Z-depth map (float32 metres, H x W) of a flat road seen by ``camera``.

    Row v below the horizon row ``horizon_v`` (pixels, at the camera's size) gets
    z = fy h / (v - v_h), capped at ``max_depth_m`` so that rows just below the horizon stay
    finite; rows on and above the horizon are far (+inf): everything there is treated as sky.
    The prior ignores everything standing on the road: a vehicle's pixels get the depth of
    the road at their row, so its upper part reads too far.
    """
    v = np.arange(camera.height, dtype=np.float64) - float(horizon_v)
    z = np.full(camera.height, np.inf)
    below = v > 0
    z[below] = np.minimum(camera.fy * camera_height_m / v[below], max_depth_m)
    column = z.astype(np.float32)[:, None]
    return np.repeat(column, camera.width, axis=1)

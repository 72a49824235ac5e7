"""KITTI LiDAR depth: calibration files, velodyne scans, projection and densification.

Units: points and depth in metres, image coordinates in pixels. A depth map is float32
z-depth in the rectified camera frame; in a sparse map 0 means "no point", in a dense map
+inf means far: the sky (found from the image, :mod:`weathergen.depth.sky`), or, without a
sky mask, everything above the LiDAR's top beam.

Projection follows the KITTI raw devkit: x_img = P_rect_0X . R_rect_00 . [R|T]_velo_to_cam . X_velo.
Densification follows IP-Basic's fast fill (Ku et al., "In Defense of Classical Image
Processing: Fast Depth Completion on the CPU", CRV 2018): invert, dilate with a diamond
kernel, close, fill holes with larger dilations, median and Gaussian smoothing.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from weathergen.errors import DatasetError

CAM_TO_CAM_KEYS = ("P_rect_02", "P_rect_03", "R_rect_00")
VELO_TO_CAM_KEYS = ("R", "T")

# raw-layout keys (calib_cam_to_cam.txt, calib_velo_to_cam.txt) and the object benchmark's
# per-frame keys (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo)
_SHAPES = (
    (re.compile(r"^(P_rect_\d\d|P\d|Tr_\w+)$"), (3, 4)),
    (re.compile(r"^(R_rect_\d\d|R_\d\d|K_\d\d|R|R0_rect)$"), (3, 3)),
    (re.compile(r"^(T_\d\d|T)$"), (3,)),
)

DIAMOND_KERNEL_5 = np.array(
    [
        [0, 0, 1, 0, 0],
        [0, 1, 1, 1, 0],
        [1, 1, 1, 1, 1],
        [0, 1, 1, 1, 0],
        [0, 0, 1, 0, 0],
    ],
    dtype=np.uint8,
)
# the frame around the pixels to fill that fill_nearest's distance transform reads, pixels
NEAREST_MARGIN_PX = 16


def _shape_of(key: str) -> tuple[int, ...] | None:
    for pattern, shape in _SHAPES:
        if pattern.match(key):
            return shape
    return None


def _default_required(path: Path) -> tuple[str, ...]:
    if "cam_to_cam" in path.name:
        return CAM_TO_CAM_KEYS
    if "velo_to_cam" in path.name:
        return VELO_TO_CAM_KEYS
    return ()


def read_calib_file(
    path: str | os.PathLike, required: tuple[str, ...] | None = None
) -> dict[str, np.ndarray]:
    """Parse a KITTI calibration file (``key: v1 v2 ...`` per line) into float64 arrays.

    Known matrices are reshaped: P_rect_XX / PX / Tr_* 3 x 4, R_rect_XX / R_XX / K_XX / R /
    R0_rect 3 x 3, T_XX / T length 3; other numeric keys stay 1-D. Lines with non-numeric
    values of unknown keys (``calib_time``) are skipped. ``required`` defaults, by file name,
    to P_rect_02, P_rect_03, R_rect_00 for ``calib_cam_to_cam.txt`` and R, T for
    ``calib_velo_to_cam.txt``. Raises DatasetError naming the file and the key when the file
    is missing, a required key is absent, or a known key has the wrong number of values or a
    non-numeric value.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(str(path), "calibration file not found")
    if required is None:
        required = _default_required(path)
    out: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if ":" not in line:
            continue
        key, _, value = line.partition(":")
        key = key.strip()
        shape = _shape_of(key)
        try:
            values = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            if shape is not None or key in required:
                raise DatasetError(
                    str(path), f"key {key!r} (line {lineno}) has a non-numeric value"
                ) from None
            continue
        if shape is not None:
            if values.size != int(np.prod(shape)):
                raise DatasetError(
                    str(path),
                    f"key {key!r} (line {lineno}) has {values.size} values, "
                    f"expected {int(np.prod(shape))}",
                )
            values = values.reshape(shape)
        out[key] = values
    for key in required:
        if key not in out:
            raise DatasetError(str(path), f"missing calibration key {key!r}")
    return out


def velo_to_cam_matrix(velo_calib: dict[str, np.ndarray]) -> np.ndarray:
    """4 x 4 rigid transform [R|T; 0 0 0 1] from velodyne to camera-0 coordinates (metres)."""
    m = np.eye(4)
    m[:3, :3] = velo_calib["R"]
    m[:3, 3] = velo_calib["T"]
    return m


def projection_matrix(
    cam_calib: dict[str, np.ndarray], velo_calib: dict[str, np.ndarray], cam: int = 2
) -> np.ndarray:
    """3 x 4 matrix P_rect_0X . R_rect_00 . [R|T]_velo_to_cam taking velodyne points to pixels."""
    if cam not in (2, 3):
        raise ValueError(f"cam must be 2 (left colour) or 3 (right colour), got {cam}")
    r_rect = np.eye(4)
    r_rect[:3, :3] = cam_calib["R_rect_00"]
    return cam_calib[f"P_rect_0{cam}"] @ r_rect @ velo_to_cam_matrix(velo_calib)


def load_velodyne(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI velodyne scan (.bin of float32 x, y, z, reflectance) as an N x 4 array."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(str(path), "velodyne scan not found")
    size = path.stat().st_size
    if size % 16:
        raise DatasetError(
            str(path), f"size {size} bytes is not a multiple of 16 (float32 x, y, z, r)"
        )
    return np.fromfile(str(path), dtype=np.float32).reshape(-1, 4)


def project_to_depth(
    points: np.ndarray,
    proj: np.ndarray,
    image_size: tuple[int, int],
    out_size: tuple[int, int] | None = None,
    min_depth_m: float = 0.1,
) -> np.ndarray:
    """Rasterise velodyne points into a sparse z-depth map (float32 metres, 0 = no point).

    ``proj`` is the 3 x 4 matrix of :func:`projection_matrix`; ``image_size`` = (w, h) is the
    size the matrix refers to and ``out_size`` = (W, H) the raster size (default: the same).
    Points behind the LiDAR (x_velo <= 0) or closer than ``min_depth_m`` to the image plane
    are dropped. Pixel centres map like ``cv2.resize`` (u' = (u + 0.5) W / w - 0.5); when
    several points land on one pixel the nearest wins.
    """
    w, h = image_size
    out_w, out_h = out_size if out_size is not None else image_size
    pts = np.asarray(points, dtype=np.float32)
    xyz = pts[:, :3]
    p = np.asarray(proj, dtype=np.float32)
    z = xyz @ p[2, :3] + p[2, 3]
    keep = np.flatnonzero((pts[:, 0] > 0) & (z > min_depth_m))
    z = z[keep]
    u = (xyz @ p[0, :3] + p[0, 3])[keep] / z
    v = (xyz @ p[1, :3] + p[1, 3])[keep] / z
    col = np.floor((u + 0.5) * (out_w / w)).astype(np.int64)
    row = np.floor((v + 0.5) * (out_h / h)).astype(np.int64)
    inside = (col >= 0) & (col < out_w) & (row >= 0) & (row < out_h)
    depth = np.full((out_h, out_w), np.inf, dtype=np.float32)
    np.minimum.at(depth.reshape(-1), row[inside] * out_w + col[inside], z[inside])
    cv2.threshold(depth, 1e30, 0.0, cv2.THRESH_TOZERO_INV, dst=depth)
    return depth


def topmost_point_rows(has: np.ndarray) -> np.ndarray:
    """The least row holding a point in each column of the bool H x W map ``has`` (int64,
    length W; H where a column has none), from the points' flat indices instead of a pass
    down every column."""
    h, w = has.shape
    points = np.flatnonzero(has)
    top = np.full(w, h, dtype=np.int64)
    np.minimum.at(top, points % w, points // w)
    return top


def top_return_rows(sparse: np.ndarray, smooth_px: int | None = None) -> np.ndarray:
    """Row index of the topmost point in each column (int64, length W), smoothed across columns.

    Columns without any point take the value interpolated from their neighbours; with no
    point at all every column gets H (everything is above the top return). The profile is
    median-filtered over ``smooth_px`` columns (default about W / 64, odd) so that columns
    the top beam happens to miss are not cut down, nor single stray returns raised.
    """
    h, w = sparse.shape
    top = topmost_point_rows(sparse > 0)  # h where a column has none, replaced below
    has = top < h
    if not has.any():
        return top
    top = top.astype(np.float64)
    if not has.all():
        cols = np.arange(w)
        top = np.interp(cols, cols[has], top[has])
    size = smooth_px if smooth_px is not None else max(3, (w // 64) | 1)
    if size > 1:
        top = ndimage.median_filter(top, size=size, mode="nearest")
    return np.rint(top).astype(np.int64)


def fill_nearest(
    values: np.ndarray, invalid: np.ndarray, targets: np.ndarray | None = None
) -> np.ndarray:
    """Give each pixel of ``targets`` (default ``invalid``) the value of the nearest valid pixel.

    ``invalid`` marks the pixels that may not serve as a source; distances are Euclidean
    (OpenCV's 5 x 5 distance-transform mask). Returns a filled copy of ``values``, or
    ``values`` itself when there is nothing to fill or no valid pixel at all.

    The transform runs on the targets' bounding box grown by ``NEAREST_MARGIN_PX`` when every
    target's nearest source lies within half that margin, on the whole frame otherwise: the
    same source for every target (see :func:`_nearest_values`).
    """
    targets = invalid if targets is None else targets
    if not targets.any() or invalid.all():
        return values
    out = values.copy()
    rows, cols = np.flatnonzero(targets.any(axis=1)), np.flatnonzero(targets.any(axis=0))
    m = NEAREST_MARGIN_PX
    box = np.s_[
        max(0, rows[0] - m) : rows[-1] + 1 + m,
        max(0, cols[0] - m) : cols[-1] + 1 + m,
    ]
    near = _nearest_values(values[box], invalid[box], targets[box], m / 2)
    if near is None:
        out[targets] = _nearest_values(values, invalid, targets, None)
    else:
        out[box][targets[box]] = near
    return out


def _nearest_values(
    values: np.ndarray, invalid: np.ndarray, targets: np.ndarray, reach_px: float | None
) -> np.ndarray | None:
    """The value of the nearest valid pixel at each of ``targets`` (raster order), or None
    when ``reach_px`` is given and some target's nearest valid pixel is farther.

    OpenCV's 5 x 5 chamfer transform takes each pixel's distance and source from its
    neighbours in two raster passes (first strict minimum wins). A chamfer path of length d
    stays within d pixels (no step moves more pixels than it costs), so every distance and
    tie that decides a target at distance d is found within d + 3 pixels of it: a window
    holding that much around every target gives the whole frame's sources.
    """
    dist, labels = cv2.distanceTransformWithLabels(
        invalid.astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    if reach_px is not None and not dist[targets].max() <= reach_px:
        return None
    # DIST_LABEL_PIXEL numbers the source pixels 1, 2, ... in raster order.
    return values[~invalid][labels[targets] - 1]


def _coarse_dilate(inv: np.ndarray, factor: int = 4, kernel: int = 31) -> np.ndarray:
    """Grey dilation with a window of about ``factor * kernel`` pixels, run at 1 / ``factor``."""
    h, w = inv.shape
    pooled = cv2.dilate(inv, np.ones((factor, factor), np.uint8))[::factor, ::factor]
    pooled = cv2.dilate(np.ascontiguousarray(pooled), np.ones((kernel, kernel), np.uint8))
    return cv2.resize(pooled, (w, h), interpolation=cv2.INTER_NEAREST)


def _fill(sparse: np.ndarray, top: np.ndarray, max_depth_m: float, extra_passes: int) -> np.ndarray:
    """IP-Basic fill of ``sparse`` (metres); +inf above row ``top[col]`` and where unfilled.

    Each fill into the empty pixels is a ``cv2.copyTo`` under the boolean mask seen as
    8-bit (0 / 1): np.copyto(where=)'s values at a quarter of its time."""
    h, _ = sparse.shape
    above = np.arange(h)[:, None] < top[None, :]
    below = (~above).view(np.uint8)  # 0 / 1
    invert = np.float32(max_depth_m + 1.0)
    inv = invert - cv2.min(sparse, float(max_depth_m))
    # Pixels without a point (inverted value ~ invert) become 0; points have z > 0.05 m.
    inv = cv2.threshold(inv, float(invert) - 0.05, 0.0, cv2.THRESH_TOZERO_INV)[1]
    inv = cv2.dilate(inv, DIAMOND_KERNEL_5)
    inv = cv2.morphologyEx(inv, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    for size in (7, 31):
        empty8 = (inv < 0.1).view(np.uint8)
        inv = cv2.copyTo(cv2.dilate(inv, np.ones((size, size), np.uint8)), empty8, inv)
    for _ in range(extra_passes):
        empty8 = (inv < 0.1).view(np.uint8)
        if not cv2.countNonZero(cv2.bitwise_and(empty8, below)):
            break
        inv = cv2.copyTo(_coarse_dilate(inv), empty8, inv)
    inv = cv2.medianBlur(inv, 5)
    inv = cv2.copyTo(cv2.GaussianBlur(inv, (5, 5), 0), (inv > 0.1).view(np.uint8), inv)
    empty = inv < 0.1
    holes = empty & ~above
    if holes.any():
        inv = fill_nearest(inv, empty, holes)
        empty = inv < 0.1
    dense = invert - inv
    np.copyto(dense, np.float32(np.inf), where=empty | above)
    return dense


def densify(
    sparse: np.ndarray,
    stereo: np.ndarray | None = None,
    max_depth_m: float = 120.0,
    extra_passes: int = 2,
    sky: np.ndarray | None = None,
) -> np.ndarray:
    """Complete a sparse LiDAR z-depth map (metres, 0 = none) into a dense one (metres, +inf far).

    IP-Basic fast fill on inverted depth (so that dilation keeps the nearest surface): diamond
    5 x 5 dilation, 5 x 5 closing, 7 x 7 then 31 x 31 dilation into the remaining holes, then
    up to ``extra_passes`` ~124 x 124 dilations (run at quarter size) while holes remain below
    the top return, 5 x 5 median and 5 x 5 Gaussian smoothing; what is still empty below the
    top return takes the nearest filled value. Depth is capped at ``max_depth_m``. All kernel
    sizes are in output pixels (tuned for ~1024 x 512).

    Above the topmost return of each column (:func:`top_return_rows`) there is no measurement.
    ``stereo`` (dense z-depth of the same size, metres, +inf or 0 where unknown) gives depth
    there where it has some. With a ``sky`` mask (:func:`weathergen.depth.sky.sky_mask`) the
    sky alone is far (+inf): every other pixel above the top return takes the depth of its
    column's highest filled pixel (IP-Basic's top extrapolation: structure that reaches above
    the beam, a truck cab or a tree, is upright), median-smoothed across W / 64 columns, and a
    measured return is never far. Without a mask everything above the top return is far.
    """
    sparse = np.asarray(sparse, dtype=np.float32)
    h, w = sparse.shape
    dense = np.full((h, w), np.inf, dtype=np.float32)
    rows_with_points = np.flatnonzero((sparse > 0).any(axis=1))
    if rows_with_points.size:
        # Rows above the first return are far in every column: process only the rest.
        r0 = int(rows_with_points[0])
        top = top_return_rows(sparse)
        dense[r0:] = _fill(sparse[r0:], top - r0, max_depth_m, extra_passes)
    if stereo is not None:
        dense = fuse_depth(dense, stereo, max_depth_m=max_depth_m)
    if sky is None:
        return dense
    if sky.shape != (h, w):
        raise ValueError(f"sky mask is {sky.shape}, depth is {h} x {w}")
    points = (sparse > 0) & ~np.isfinite(dense)
    dense[points] = np.minimum(sparse[points], max_depth_m)
    return extrapolate_up(dense, sky)


def extrapolate_up(dense: np.ndarray, sky: np.ndarray) -> np.ndarray:
    """Give every far (+inf) pixel outside ``sky`` a finite depth (metres); the sky stays +inf.

    Each column's highest finite depth is carried up to the top (upright structure), the
    per-column profile median-smoothed across about W / 64 columns; columns with no finite
    depth and any pixel still far take the nearest finite value. Returns a new array.
    """
    out = np.array(dense, dtype=np.float32)
    finite = np.isfinite(out)
    h, w = out.shape
    todo = ~finite & ~sky
    if not todo.any() or not finite.any():
        out[sky] = np.inf
        return out
    has = finite.any(axis=0)
    first = finite.argmax(axis=0)
    profile = np.where(has, out[first, np.arange(w)], np.nan)
    cols = np.arange(w)
    profile = np.interp(cols, cols[has], profile[has])
    profile = ndimage.median_filter(profile, size=max(3, (w // 64) | 1), mode="nearest")
    above = np.arange(h)[:, None] < np.where(has, first, h)[None, :]
    fill = todo & above
    np.copyto(out, profile.astype(np.float32)[None, :], where=fill)
    rest = ~np.isfinite(out) & ~sky
    if rest.any():
        out = fill_nearest(out, ~np.isfinite(out), rest)
    np.copyto(out, np.float32(np.inf), where=sky)
    return out


def fuse_depth(
    lidar_dense: np.ndarray, stereo_dense: np.ndarray, max_depth_m: float = 120.0
) -> np.ndarray:
    """LiDAR depth where it is finite, stereo depth where LiDAR has no coverage (metres).

    Pixels that are far (+inf) in ``lidar_dense`` (above the top beam) take the stereo depth
    where it is finite, positive and within ``max_depth_m``; sky without a valid disparity
    stays +inf.
    """
    out = np.array(lidar_dense, dtype=np.float32)
    stereo = np.asarray(stereo_dense, dtype=np.float32)
    if stereo.shape != out.shape:
        raise ValueError(f"stereo depth is {stereo.shape}, LiDAR depth is {out.shape}")
    fill = ~np.isfinite(out) & np.isfinite(stereo) & (stereo > 0) & (stereo <= max_depth_m)
    out[fill] = stereo[fill]
    return out

"""Free space: the row where the road ends in every column of a driving image.

The free-space model of the stixel world (Badino et al. 2007, 2009): in each image column the
road runs from the bottom of the frame up to one boundary row, where the first upright thing
(a vehicle, a kerb stone, a tree, a wall) stands on it. The boundary of all columns is found at
once by dynamic programming, so that it is continuous along an object and jumps only where
the evidence says so (no column seams), from a per-pixel *non-road cost* in [0, 1]:

- **appearance:** the CIELAB chroma (a, b) of the road is sampled in the ego corridor at the
  bottom of the frame as ``ROAD_MODES`` clusters (sunlit and shadowed asphalt); a pixel
  further than ``tolerance`` robust spreads (MAD) from every mode is unlike the road (grass,
  most paint colours, foliage);
- **edges:** the vertical gradient of *log* luminance (an edge of a given reflectance ratio
  counts the same in the shade as in the sun), averaged along its row over ``edge_width_m``
  (speckle in the asphalt fades, the long edges of a bumper or a kerb stay): the bottom of a
  vehicle or a wall is an edge in any light, where its colour may match the asphalt (grey
  cars, a dark cab in the shadow).

Road paint is removed first: a bright mark narrower than ``paint_width_m`` at its row's depth
(lane lines, arrows) is opened away, so lane lines are neither unlike the road nor edges.

The cost of a boundary at row b of a column is the non-road cost of the pixels below it (they
are called road) plus the road-likeness of the pixels in the band ``band_m`` metres tall just
above it (they are called upright, so something at least that tall must stand there): a lane
mark, a tar seam or a shadow edge is a thin line with road above it and does not end the
road; a car's bumper, with the car above it, does. Adjacent columns pay ``smooth`` per row of
difference between their boundaries, at most ``jump`` (a real object's side). A column whose
road reaches the horizon has its boundary on the first row below the horizon.

Units: pixels of the image given, metres for the sizes; the work is done at ``work_width_px``
columns (the image's own width when smaller) with square pixels, and the rows come back at
the image's scale.
"""

from __future__ import annotations

import cv2
import numpy as np

from weathergen.camera import Camera

WORK_WIDTH_PX = 512
ROAD_MODES = 2  # colour clusters of the road sample (sunlit / shadowed asphalt)
ROAD_SAMPLE_ROWS = 0.35  # bottom fraction of the rows below the horizon that samples the road
CORRIDOR_M = 1.8  # half-width of the ego corridor that samples the road, metres
SPREAD_FLOOR = 2.0  # least spread of the chroma a, b (CIELAB, 0-255 scale)
TOLERANCE = 3.0  # spreads from every road mode at which a pixel starts to be unlike the road
EDGE_SCALE = 0.05  # log-luminance step between rows at which an edge counts fully
PAINT_WIDTH_M = 0.3  # widest bright road mark removed before the road is read, metres
MARK_DEPTH_M = 0.3  # deepest band painted or worn across the road that is removed, metres
BAND_M = 0.5  # least height of what ends the road, metres
SMOOTH = 0.05  # cost per row of boundary difference between adjacent columns
JUMP = 2.0  # most a boundary jump between adjacent columns costs
EDGE_WIDTH_M = 0.5  # edges are averaged along their row over this width, metres


def px_per_metre_up(rows: np.ndarray, horizon_v: float, camera_height_m: float) -> np.ndarray:
    """Pixels per metre of an upright thing standing on the road at each of ``rows`` (0 at or
    above the horizon): (v - v_h) / h, which holds for any focal length."""
    return np.maximum(np.asarray(rows, dtype=np.float64) - horizon_v, 0.0) / camera_height_m


def filter_rows(
    image: np.ndarray, sizes_px: np.ndarray, op: str = "open", vertical: bool = False
) -> np.ndarray:
    """Each row of ``image`` (H x W or H x W x C) filtered with a line whose length in pixels
    is that row's ``sizes_px``, along the row or, with ``vertical``, across it: ``op`` is
    ``"open"`` (bright marks thinner than the line removed), ``"close"`` (dark ones) or
    ``"mean"`` (a box mean)."""
    out = image.copy()
    k = np.maximum(1, np.rint(sizes_px)).astype(int) | 1
    morph = {"open": cv2.MORPH_OPEN, "close": cv2.MORPH_CLOSE}
    for size in np.unique(k):
        if size <= 1:
            continue
        rows = np.flatnonzero(k == size)
        lo, hi = int(rows[0]), int(rows[-1]) + 1
        # a line along the rows reads its own row alone: no rows around the band
        pad = min(lo, int(size)) if vertical else 0
        band = image[lo - pad : hi + pad]
        shape = (1, int(size)) if vertical else (int(size), 1)
        if op == "mean":
            done = cv2.blur(band, shape, borderType=cv2.BORDER_REPLICATE)
        else:
            line = cv2.getStructuringElement(cv2.MORPH_RECT, shape)
            done = cv2.morphologyEx(band, morph[op], line, borderType=cv2.BORDER_REPLICATE)
        out[rows] = done[rows - lo + pad]
    return out


def remove_road_marks(
    image: np.ndarray,
    camera: Camera,
    horizon_v: float,
    camera_height_m: float,
    paint_width_m: float = PAINT_WIDTH_M,
    mark_depth_m: float = MARK_DEPTH_M,
) -> np.ndarray:
    """``image`` without the marks painted or worn into a flat road: bright lines narrower than
    ``paint_width_m`` across (lane lines, arrows), and bright or dark bands shallower than
    ``mark_depth_m`` along the road (stop lines, tar seams, cracks, a pole's shadow). A mark
    that deep on the road spans f_y h d / z^2 rows at depth z, where an upright thing of that
    size spans f_y d / z, z / h times more: what stands is kept."""
    rows = np.arange(image.shape[0], dtype=np.float64)
    up = px_per_metre_up(rows, horizon_v, camera_height_m)  # px per metre standing: fy / z
    across = up * camera.fx / camera.fy
    # f_y h d / z^2 rows, and one more for the blur of a resized image
    along = np.where(up > 0, mark_depth_m * up * up * camera_height_m / camera.fy + 1.0, 0.0)
    clean = filter_rows(image, paint_width_m * across, "open")
    clean = filter_rows(clean, along, "open", vertical=True)
    return filter_rows(clean, along, "close", vertical=True)


def road_features(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H x W x 2 chroma: CIELAB a, b on the 0-255 scale; H x W edge strength in [0, 1]) of a
    uint8 RGB image. The edge strength of a row is its log-luminance step |log(L + 8)| to the
    row below ([1, 2, 1] / 4 along the row) over ``EDGE_SCALE``, less half a scale (noise),
    clipped to [0, 1]. Lightness and texture are left out of the
    colour: measured on the shared KITTI frames against their LiDAR, 12 % of the road's
    returns and 10 % of the vehicles' lay more than 3 spreads from the road in lightness (sun
    and shade), 29 % and 31 % in texture: no evidence either way, only noise."""
    smooth = cv2.GaussianBlur(image, (3, 3), 0.8)
    # the 8-bit planes split and merged by OpenCV, then to float32 (the same values as the
    # float32 LAB image's channels; NumPy's copy of a 2-wide last axis is slow)
    lum, a, b = cv2.split(cv2.cvtColor(smooth, cv2.COLOR_RGB2LAB))
    log_lum = np.log(lum.astype(np.float32) + 8.0)
    # the step between a row and the row below it belongs to the row above the step: the
    # lowest row of what stands on the road, not the road under it
    step = np.zeros_like(log_lum)
    step[:-1] = np.abs(log_lum[:-1] - log_lum[1:])
    dv = cv2.filter2D(step, -1, np.array([[0.25, 0.5, 0.25]], np.float32))
    edge = np.clip(dv / EDGE_SCALE - 0.5, 0.0, 1.0)
    return cv2.merge([a, b]).astype(np.float32), edge


def road_modes(
    features: np.ndarray, sample: np.ndarray, k: int = ROAD_MODES, max_pixels: int = 20000
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Clusters (centre, robust spread) of the ``features`` at the pixels ``sample`` (H x W
    bool): k-means (seeded: the same image gives the same modes), then each cluster holding
    at least 5 % of the sample gives its median and 1.4826 x MAD, floored by
    ``SPREAD_FLOOR``. Empty sample: no modes."""
    pixels = features[sample].astype(np.float32)
    if len(pixels) > max_pixels:
        pixels = pixels[:: len(pixels) // max_pixels]
    k = min(k, len(pixels))
    if k == 0:
        return []
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    cv2.setRNGSeed(0)
    _, labels, _ = cv2.kmeans(pixels, k, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
    modes = []
    for j in range(k):
        members = pixels[labels.ravel() == j]
        if len(members) < 0.05 * len(pixels):
            continue
        centre = np.median(members, axis=0)
        spread = np.maximum(1.4826 * np.median(np.abs(members - centre), axis=0), SPREAD_FLOOR)
        modes.append((centre, spread))
    return modes


def non_road_cost(
    image: np.ndarray,
    camera: Camera,
    horizon_v: float,
    camera_height_m: float,
    tolerance: float = TOLERANCE,
    paint_width_m: float = PAINT_WIDTH_M,
    edge_width_m: float = EDGE_WIDTH_M,
    corridor_m: float = CORRIDOR_M,
) -> np.ndarray:
    """Per-pixel cost (float32 H x W in [0, 1]) of calling a pixel of ``image`` (uint8 RGB at
    the camera's size) road: the larger of its colour term (0 within ``tolerance`` spreads of
    a road mode, 1 at twice that) and its log-luminance edge strength, after removing road
    paint narrower than ``paint_width_m``. No road sample (horizon at the bottom): all 1."""
    h, w = image.shape[:2]
    rows = np.arange(h, dtype=np.float64)
    px_per_m_across = px_per_metre_up(rows, horizon_v, camera_height_m) * camera.fx / camera.fy
    clean = remove_road_marks(image, camera, horizon_v, camera_height_m, paint_width_m)
    features, edge = road_features(clean)
    edge = filter_rows(edge, edge_width_m * px_per_m_across, "mean")
    dv = rows[:, None] - horizon_v
    u = np.arange(w, dtype=np.float64)[None, :]
    corridor = np.abs(u - camera.cx) <= corridor_m * px_per_m_across[:, None]
    sample = corridor & (dv > 2) & (dv > (1.0 - ROAD_SAMPLE_ROWS) * (h - 1 - horizon_v))
    modes = road_modes(features, sample)
    if not modes:
        return np.ones((h, w), np.float32)
    # chroma a and b as planes: the largest of two channels' distances is np.maximum of the
    # planes' (the same float32 values; a max over a last axis of 2 is slow)
    planes = cv2.split(features)
    distance = np.full((h, w), np.inf, np.float32)
    for centre, spread in modes:
        far = [np.abs(plane - c) / s for plane, c, s in zip(planes, centre, spread, strict=True)]
        np.minimum(distance, np.maximum(far[0], far[1]), out=distance)
    colour = np.clip((distance - tolerance) / tolerance, 0.0, 1.0)
    return np.maximum(colour, edge).astype(np.float32)


def boundary_dp(
    cost: np.ndarray,
    horizon_v: float,
    camera_height_m: float,
    band_m: float = BAND_M,
    smooth: float = SMOOTH,
    jump: float = JUMP,
) -> np.ndarray:
    """Free-space boundary (int64, one row per column) of a non-road ``cost`` map (H x W in
    [0, 1]): the lowest row of what stands on the road, or the first row below the horizon
    where the road reaches it. See the module docstring for the energy; exact minimum by
    dynamic programming over the columns (Viterbi)."""
    h, w = cost.shape
    v0 = max(0, int(np.floor(horizon_v)) + 1)
    if v0 >= h:
        return np.full(w, h - 1, np.int64)
    rows = np.arange(v0, h)
    n = len(rows)
    c = np.vstack([np.zeros((1, w)), np.cumsum(cost[v0:], axis=0, dtype=np.float64)])
    i = np.arange(n)
    below = c[n] - c[i + 1]  # rows b+1 .. h-1 called road
    band = np.maximum(1, np.rint(band_m * px_per_metre_up(rows, horizon_v, camera_height_m)))
    lo = np.maximum(0, i - band.astype(int) + 1)
    above = (i + 1 - lo)[:, None] - (c[i + 1] - c[lo])  # rows lo .. b called upright
    unary = np.vstack([c[n][None, :], below + above])  # state 0: road up to the horizon
    states = np.arange(n + 1)
    pair = np.minimum(smooth * np.abs(states[:, None] - states[None, :]), jump)
    total = unary[:, 0].copy()
    back = np.zeros((w, n + 1), np.int64)
    # one (n + 1) x (n + 1) work array for all columns and the unary terms column by column in
    # contiguous rows: the same operations as a fresh array per column, without the allocation
    unary_cols = np.ascontiguousarray(unary.T)
    step = np.empty_like(pair)
    for col in range(1, w):
        np.add(total[None, :], pair, out=step)
        np.argmin(step, axis=1, out=back[col])
        total = step[states, back[col]]
        total += unary_cols[col]
    state = np.empty(w, np.int64)
    state[-1] = int(np.argmin(total))
    for col in range(w - 1, 0, -1):
        state[col - 1] = back[col, state[col]]
    return np.where(state == 0, v0, rows[np.maximum(state - 1, 0)]).astype(np.int64)


def free_space(
    image: np.ndarray,
    camera: Camera,
    horizon_v: float,
    camera_height_m: float,
    work_width_px: int = WORK_WIDTH_PX,
) -> np.ndarray:
    """Free-space boundary row (float64 pixels of ``image``, one per column) of ``image``
    (uint8 RGB at the camera's size): :func:`non_road_cost` then :func:`boundary_dp` at
    ``work_width_px`` columns; the road is below the boundary, and a boundary at or above
    the horizon row means the road reaches the horizon."""
    h, w = image.shape[:2]
    # square pixels at the work size (fx = fy there): a frame stretched to another aspect
    # (KITTI's 1242 x 375 to 1024 x 512) is read as the camera saw it, not with its edges
    # smeared over more rows
    ws = min(w, work_width_px)
    hs = max(1, round(h * ws / w * camera.fx / camera.fy))
    sx, sy = w / ws, h / hs
    small = (
        image if (ws, hs) == (w, h) else cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
    )
    cam = camera if (ws, hs) == (w, h) else camera.resized(ws, hs)
    horizon_s = (horizon_v + 0.5) / sy - 0.5
    cost = non_road_cost(small, cam, horizon_s, camera_height_m)
    bound = boundary_dp(cost, horizon_s, camera_height_m)
    # the boundary's work row spans sy image rows: its lowest one is the contact
    full = (bound + 1.0) * sy - 1.0
    centres = (np.arange(ws) + 0.5) * sx - 0.5
    out = np.interp(np.arange(w, dtype=np.float64), centres, full)
    # a column whose road reaches the horizon keeps it there, not an interpolated row
    reach = bound <= np.floor(horizon_s) + 1
    nearest = np.clip(np.floor((np.arange(w) + 0.5) / sx).astype(int), 0, ws - 1)
    return np.where(reach[nearest], np.floor(horizon_v) + 1.0, out)

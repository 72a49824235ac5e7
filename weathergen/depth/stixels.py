"""Obstacle-aware ground prior (stixel-style) for images without measured depth.

The flat-road prior (:func:`weathergen.depth.ground.flat_road_depth`) gives every pixel the
depth of the road at its row, so a vehicle's upper part reads as far as the road behind it.
Here the image decides what is road. The road's CIELAB colour and local gradient energy are
sampled in a corridor +-``corridor_m`` either side of the camera at the bottom of the frame
and tracked row by row up to the horizon, so the reference follows the road's slow change of
shade with distance but not a vehicle that covers the corridor. Pixels that differ from
their row's road are *non-road*. The non-road mask is cleaned with sizes in metres converted
to pixels by the flat-road geometry at each row: runs narrower than ``min_width_m`` (lane
paint, cracks) and shallower than ``min_height_m`` (stop lines, seams, distant shadows) are
dropped, gaps up to ``gap_m`` tall are bridged.

Every column is then read from the bottom up, as in the stixel world (Badino et al. 2009):
road pixels below the horizon get the flat-road depth z = f_y h / (v - v_h); a non-road run
whose lowest row (its ground contact) lies below the horizon is upright structure and takes,
up to ``max_height_m`` above the ground, the constant depth of that contact row. Above the
horizon, pixels that look like the top band of the frame (sky, tree crowns:
:func:`background_mask`) or that the optional ``sky`` mask marks end a run. Everything else
(above the horizon and not part of a run from below, above a run's top) is far (``far_m``,
+inf by default: treated as sky). With a sky mask only the sky is far: what is neither sky
nor road nor upright structure (the trees, poles and hills that rise above a barrier, a kerb
or a vehicle) is *scenery*, which stands behind the upright structure its column sees, so it
takes a lower bound (:func:`scenery_depth`: the farthest ground contact of upright structure
in the column and in the columns within ``scenery_width_m`` of it at that depth, so a near
vehicle does not pull the trees behind it forward, smoothed across columns), at most
``max_depth_m``. Before, it
was all ``max_depth_m``: on TuSimple frames (trees 20-60 m away behind the barrier) fog of MOR
350 m, t(200 m) = 0.18, erased the upper third of the frame. Units: metres and pixels at the
image's size.

Limits: the road model is appearance only. Hard shadows, road paint patches and grey vehicles
whose bodies match the asphalt (crowded, sunny KITTI scenes) are misread in places; the
default ``max_height_m`` (4 m, a truck) also gives roadside scenery above a kerb or barrier
the barrier's depth up to that height, and a large vehicle that fills the top band of the
frame is taken for background above the horizon. A sky mask (``sky``) keeps the sky far.
Scenery depth is a lower bound: distant hills just above the horizon, seen over a barrier or
a car ahead, take that structure's depth, so they keep more contrast in fog than they would.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

from weathergen.camera import Camera
from weathergen.depth.ground import horizon_from_image, road_depth_rows

ROAD_PATCH_ROWS = 0.35  # bottom fraction of the rows below the horizon that samples the road
MIN_COLOUR_TOL = (14.0, 4.0)  # floor of the luminance / chroma spread (CIELAB, 0-255 scale)
TEXTURE_WINDOW = 7  # pixels: the gradient energy is the mean |Sobel(L)| over this window
MIN_TEXTURE_TOL = 4.0  # floor of the gradient-energy spread
TRACK_MIN_SHARE = 0.2  # share of a row's corridor that must match the road to update it
TRACK_RATE = 0.3  # how far a row's road reference moves toward its matching pixels
BACKGROUND_CLUSTERS = 3  # colours of the frame's top band (sky, tree crowns, hills)
SCENERY_WIDTH_M = 2.0  # metres either side of a column whose ground bounds its scenery (a car)


def _colour_differs(diff: np.ndarray, tol) -> np.ndarray:
    """Whether CIELAB differences ``diff`` (... x >= 3) exceed ``tol`` = (luminance, chroma)."""
    return (np.abs(diff[..., 0]) > tol[0]) | (np.hypot(diff[..., 1], diff[..., 2]) > tol[1])


def _track_road(
    feats: np.ndarray, corridor: np.ndarray, start: np.ndarray, tol: np.ndarray
) -> np.ndarray:
    """Road reference (H x 4) of each row, tracked from the bottom row up.

    A row's reference moves toward the median of its corridor pixels that match the row
    below's reference (``TRACK_RATE`` of the way) when at least ``TRACK_MIN_SHARE`` of them
    match, and is held otherwise: the road may change shade slowly with distance, a vehicle
    that covers the corridor does not become the road.
    """
    h = feats.shape[0]
    ref = np.empty((h, feats.shape[2]), np.float32)
    current = start.astype(np.float32)
    for row in range(h - 1, -1, -1):
        pixels = feats[row, corridor[row]]
        if len(pixels):
            d = pixels - current
            match = pixels[~(_colour_differs(d, tol) | (d[:, 3] > tol[2]))]
            if len(match) >= max(3, TRACK_MIN_SHARE * len(pixels)):
                current = current + TRACK_RATE * (np.median(match, axis=0) - current)
        ref[row] = current
    return ref


def non_road_mask(
    image: np.ndarray,
    camera: Camera,
    horizon_v: float,
    camera_height_m: float,
    corridor_m: float = 6.0,
    tolerance: float = 3.0,
) -> np.ndarray:
    """Pixels (H x W bool) whose colour or texture differs from the road of their row.

    ``image`` is uint8 RGB. Features: CIELAB L, a, b and the local gradient magnitude of L.
    The road is sampled in the corridor |X| <= ``corridor_m`` metres either side of the
    principal point on the flat road: its median and spread (MAD) over the bottom
    ``ROAD_PATCH_ROWS`` of the rows below the horizon, then tracked row by row up to the
    horizon (:func:`_track_road`) and held above it. A pixel is non-road where its
    luminance, chroma or texture excess lies more than ``tolerance`` spreads from its row's
    road.
    """
    h, w = image.shape[:2]
    smooth = cv2.GaussianBlur(image, (5, 5), 1.0)
    lab = cv2.cvtColor(smooth, cv2.COLOR_RGB2LAB).astype(np.float32)
    grad = np.hypot(
        cv2.Sobel(lab[..., 0], cv2.CV_32F, 1, 0), cv2.Sobel(lab[..., 0], cv2.CV_32F, 0, 1)
    )
    feats = np.dstack([lab, cv2.blur(grad, (TEXTURE_WINDOW, TEXTURE_WINDOW))])
    dv = np.arange(h, dtype=np.float64)[:, None] - float(horizon_v)
    half_px = corridor_m * camera.fx * dv / (camera.fy * camera_height_m)
    u = np.arange(w, dtype=np.float64)[None, :]
    corridor = (dv > 2) & (np.abs(u - camera.cx) <= half_px)
    top = int(min(h - 2, max(horizon_v + 1, h - ROAD_PATCH_ROWS * (h - horizon_v))))
    patch = feats[top:][corridor[top:]]
    if len(patch) == 0:  # horizon at the bottom: no road to sample
        return np.ones((h, w), bool)
    start = np.median(patch, axis=0)
    mad = 1.4826 * np.median(np.abs(patch - start), axis=0)
    tol = tolerance * np.array(
        [
            max(float(mad[0]), MIN_COLOUR_TOL[0]),
            max(float(np.hypot(mad[1], mad[2])), MIN_COLOUR_TOL[1]),
            max(float(mad[3]), MIN_TEXTURE_TOL),
        ]
    )
    ref = _track_road(feats, corridor, start, tol)
    d = feats - ref[:, None, :]
    # the gradient energy is a window mean: eroding by the window takes back its halo
    window = np.ones((TEXTURE_WINDOW, TEXTURE_WINDOW), np.uint8)
    rough = cv2.erode((d[..., 3] > tol[2]).astype(np.uint8), window).astype(bool)
    return _colour_differs(d, tol) | rough


def background_mask(
    image: np.ndarray, horizon_v: float, top_fraction: float = 0.1, tolerance: float = 3.0
) -> np.ndarray:
    """Pixels above the horizon (H x W bool) that look like the top of the frame.

    The top ``top_fraction`` of the rows (above the horizon) is clustered into
    ``BACKGROUND_CLUSTERS`` CIELAB colours (sky, tree crowns, hills); a pixel above the
    horizon within ``tolerance`` spreads (MAD, floored like the road's) of a cluster holding at
    least a tenth of the band is background. It ends the upright structure below it: what
    rises above a barrier or a kerb into the trees is scenery, not the barrier.
    """
    h, w = image.shape[:2]
    band = int(min(top_fraction * h, horizon_v - 2))
    out = np.zeros((h, w), bool)
    if band < 1:
        return out
    lab = cv2.cvtColor(cv2.GaussianBlur(image, (5, 5), 1.0), cv2.COLOR_RGB2LAB)
    lab = lab.astype(np.float32)
    pixels = lab[:band].reshape(-1, 3)
    k = min(BACKGROUND_CLUSTERS, len(pixels))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    cv2.setRNGSeed(0)
    _, labels, _ = cv2.kmeans(pixels, k, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
    above = max(0, int(np.ceil(horizon_v)))
    region = lab[:above]
    for j in range(k):
        members = pixels[labels.ravel() == j]
        if len(members) < 0.1 * len(pixels):
            continue
        centre = np.median(members, axis=0)
        mad = 1.4826 * np.median(np.abs(members - centre), axis=0)
        tol_l = tolerance * max(float(mad[0]), MIN_COLOUR_TOL[0])
        tol_c = tolerance * max(float(np.hypot(mad[1], mad[2])), MIN_COLOUR_TOL[1])
        out[:above] |= ~_colour_differs(region - centre, (tol_l, tol_c))
    return out


def _row_bands(sizes: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Rows grouped by their kernel size in pixels (odd, >= 1), one group per distinct size."""
    k = np.maximum(1, np.rint(sizes)).astype(int) | 1
    return [(int(s), np.flatnonzero(k == s)) for s in np.unique(k)]


def _morph_by_row(mask: np.ndarray, sizes: np.ndarray, op: int, vertical: bool) -> np.ndarray:
    """``op`` (cv2.MORPH_*) with a line kernel whose length (pixels) varies with the row."""
    src = mask.astype(np.uint8)
    out = src.copy()
    for size, rows in _row_bands(sizes):
        if size <= 1:
            continue
        shape = (1, size) if vertical else (size, 1)
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, shape)
        out[rows] = cv2.morphologyEx(src, op, kernel, borderType=cv2.BORDER_REPLICATE)[rows]
    return out.astype(bool)


def obstacle_mask(
    non_road: np.ndarray,
    camera: Camera,
    horizon_v: float,
    camera_height_m: float,
    min_width_m: float = 0.5,
    min_height_m: float = 0.3,
    gap_m: float = 0.3,
) -> np.ndarray:
    """``non_road`` cleaned with sizes in metres at the depth of each row (H x W bool).

    At row v below the horizon, 1 m spans fx (v - v_h) / (fy h) pixels across and, standing
    upright, (v - v_h) / h pixels up. Below the horizon, horizontal runs narrower than
    ``min_width_m`` and vertical runs shorter than ``min_height_m`` are opened away, then
    vertical gaps up to ``gap_m`` are closed. Above the horizon the mask is kept as it is.
    """
    h = non_road.shape[0]
    dv = np.maximum(np.arange(h, dtype=np.float64) - float(horizon_v), 0.0)
    px_per_m_up = dv / camera_height_m
    px_per_m_across = px_per_m_up * camera.fx / camera.fy
    below = dv > 0
    mask = non_road.copy()
    opened = _morph_by_row(mask, min_width_m * px_per_m_across, cv2.MORPH_OPEN, vertical=False)
    mask[below] = opened[below]
    opened = _morph_by_row(mask, min_height_m * px_per_m_up, cv2.MORPH_OPEN, vertical=True)
    mask[below] = opened[below]
    closed = _morph_by_row(mask, gap_m * px_per_m_up, cv2.MORPH_CLOSE, vertical=True)
    mask[below] = closed[below]
    return mask


def run_bottom_rows(mask: np.ndarray) -> np.ndarray:
    """For each True pixel, the lowest row of its vertical run of True pixels (H x W int)."""
    h = mask.shape[0]
    rows = np.broadcast_to(np.arange(h)[:, None], mask.shape)
    first_false_below = np.where(mask, h, rows)
    first_false_below = np.minimum.accumulate(first_false_below[::-1], axis=0)[::-1]
    return first_false_below - 1


def scenery_depth(
    contacts: np.ndarray, fx: float, max_depth_m: float, width_m: float = SCENERY_WIDTH_M
) -> np.ndarray:
    """Depth (metres, W) of the scenery above each column, from ``contacts`` (H x W metres: the
    ground-contact depth of upright structure, NaN elsewhere).

    A column's bound is its farthest contact, widened to the columns within ``width_m`` of it
    at that depth (fx width_m / z pixels either side, the larger bound winning: a car in front
    of the barrier does not pull the trees behind the barrier forward).  The bounds are then
    smoothed across columns in inverse depth (a Gaussian of ``width_m`` at their median depth,
    normalised over the columns that have one), so the haze has no vertical seams and columns
    without structure take their neighbours'; ``max_depth_m`` where none is in reach.  At most
    ``max_depth_m``."""
    far = np.where(np.isfinite(contacts), contacts, -np.inf).max(axis=0)
    w = far.shape[0]
    bound = np.full(w, -np.inf)
    reach = np.where(far > 0, np.ceil(fx * width_m / np.maximum(far, 1e-6)), 0).astype(int)
    for c in np.flatnonzero(np.isfinite(far) & (far > 0)):
        a, b = max(0, c - reach[c]), min(w, c + reach[c] + 1)
        bound[a:b] = np.maximum(bound[a:b], far[c])
    known = np.isfinite(bound)
    if not known.any():
        return np.full(w, max_depth_m)
    sigma = fx * width_m / float(np.median(np.minimum(bound[known], max_depth_m)))
    inv = np.where(known, 1.0 / np.minimum(bound, max_depth_m), 0.0)
    num = gaussian_filter1d(inv, sigma, mode="nearest")
    den = gaussian_filter1d(known.astype(np.float64), sigma, mode="nearest")
    inv_far = 1.0 / max_depth_m
    smooth = np.where(den > 1e-3, num / np.maximum(den, 1e-3), inv_far)
    return np.minimum(1.0 / np.maximum(smooth, inv_far), max_depth_m)


def stixel_depth(
    obstacles: np.ndarray,
    camera: Camera,
    horizon_v: float,
    camera_height_m: float,
    max_height_m: float = 4.0,
    max_depth_m: float = 200.0,
    far_m: float = np.inf,
    sky: np.ndarray | None = None,
    scenery_width_m: float = SCENERY_WIDTH_M,
) -> np.ndarray:
    """Z-depth (float32 metres, H x W) from an obstacle mask and the flat-road geometry.

    Road (not ``obstacles``) below ``horizon_v`` gets f_y h / (v - v_h), capped at
    ``max_depth_m``. An obstacle run whose lowest row c is below the horizon gets the road
    depth of row c on its pixels up to ``max_height_m`` above the ground; the rest is
    ``far_m``. ``sky`` (H x W bool, optional) is always +inf and ends the runs under it; with a
    sky mask only the sky (above the horizon) is far, and the rest is scenery: the
    :func:`scenery_depth` of its column (``scenery_width_m``; ``far_m`` is not used).
    """
    h, w = obstacles.shape
    if sky is not None:
        sky = sky & (np.arange(h)[:, None] < horizon_v)  # no sky below the horizon
    z_row = road_depth_rows(camera.fy, h, horizon_v, camera_height_m, max_depth_m)
    mask = obstacles if sky is None else obstacles & ~sky
    contact = run_bottom_rows(mask)
    z_contact = z_row[np.clip(contact, 0, h - 1)]
    finite = np.isfinite(z_contact)
    height_m = np.full((h, w), np.inf)
    rise_px = contact - np.arange(h)[:, None]
    height_m[finite] = rise_px[finite] * z_contact[finite] / camera.fy
    upright = mask & (height_m <= max_height_m)
    depth = np.broadcast_to(z_row[:, None], (h, w)).copy()
    rest = (mask | ~np.isfinite(depth)) & ~upright
    depth[upright] = z_contact[upright]
    if sky is None:
        depth[rest] = far_m
    else:
        contacts = np.where(upright, z_contact, np.nan)
        depth[rest] = np.broadcast_to(
            scenery_depth(contacts, camera.fx, max_depth_m, scenery_width_m)[None, :], (h, w)
        )[rest]
        depth[sky] = np.inf
    return depth.astype(np.float32)


def obstacle_aware_depth(
    image: np.ndarray,
    camera: Camera,
    horizon_v: float,
    camera_height_m: float,
    sky: np.ndarray | None = None,
    max_height_m: float = 4.0,
    max_depth_m: float = 200.0,
    far_m: float = np.inf,
) -> np.ndarray:
    """Stixel-style z-depth (float32 metres, H x W) of ``image`` (uint8 RGB at the camera's size).

    :func:`non_road_mask` -> :func:`obstacle_mask`, less :func:`background_mask` ->
    :func:`stixel_depth`; see the module docstring for the model and the units.
    """
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(
            f"image is {image.shape[1]} x {image.shape[0]}, camera is "
            f"{camera.width} x {camera.height}"
        )
    non_road = non_road_mask(image, camera, horizon_v, camera_height_m)
    obstacles = obstacle_mask(non_road, camera, horizon_v, camera_height_m)
    obstacles &= ~background_mask(image, horizon_v)
    return stixel_depth(
        obstacles, camera, horizon_v, camera_height_m, max_height_m, max_depth_m, far_m, sky
    )


@dataclass(frozen=True)
class Prior:
    """What :func:`image_prior` read from one image (arrays at the image's size)."""

    depth: np.ndarray  # z-depth, float32 metres H x W, +inf = sky
    road: np.ndarray  # bool H x W: the free road below the horizon (flat-road depth there)
    horizon_v: float  # horizon row used, pixels
    horizon_source: str  # "image", "principal point" or "given"


def image_prior(
    image: np.ndarray,
    camera: Camera,
    camera_height_m: float,
    horizon_v: float | None = None,
    sky: np.ndarray | None = None,
) -> Prior:
    """:func:`obstacle_aware_depth` of ``image``, its road, the horizon row and its source.

    ``horizon_v`` None: the vanishing point of the image's line segments
    (:func:`weathergen.depth.ground.horizon_from_image`, source ``"image"``), else the
    principal point's row, a level camera's horizon (``"principal point"``); a number is used
    as given (``"given"``).
    """
    if horizon_v is None:
        horizon_v, found = horizon_from_image(image, camera.cy)
        source = "image" if found else "principal point"
    else:
        source = "given"
    depth = obstacle_aware_depth(image, camera, horizon_v, camera_height_m, sky=sky)
    rows = np.arange(camera.height)[:, None]
    z_row = road_depth_rows(camera.fy, camera.height, horizon_v, camera_height_m, np.inf)
    road = (rows > horizon_v) & np.isclose(depth, z_row[:, None].astype(np.float32), rtol=1e-5)
    return Prior(depth, road, float(horizon_v), source)

"""Obstacle-aware ground prior (the stixel world) for images without measured depth.

The flat-road prior (:func:`weathergen.depth.ground.flat_road_depth`) gives every pixel the
depth of the road at its row, so a vehicle's upper part reads as far as the road behind it
and a tree 10 m away above the horizon as far as the sky. Here every column is read from the
bottom up, as in the stixel world (Badino et al. 2009), and nothing but the sky is far:

1. **road:** below the column's free-space boundary (:func:`weathergen.depth.freespace.free_space`:
   one boundary for all columns by dynamic programming, so it follows the foot of a car or a
   wall) the road is flat: z = f_y h / (v - v_h), at most ``max_depth_m``. The road never
   comes back above the boundary: what stands on the road hides the road behind it.
2. **upright:** what stands on the boundary is as far as its ground contact, the boundary
   row's road depth, up to ``known_height_m`` above the ground (a car's body, a barrier, a
   trunk); from there to ``max_height_m`` (a truck) it blends, in inverse depth, into
3. **scenery:** the least depth of what stands behind the upright things, the farthest
   contact within ``SCENERY_WIDTH_M`` of the column, smoothed across columns
   (:func:`scenery_depth`): the trees over a barrier, a bridge over the road, hills over a car.
4. **along the rows** the depth of everything that stands (2 and 3) is smoothed edge-aware
   (:func:`weathergen.depth.rowfilter.smooth_rows`, ``SCENERY_WIDTH_M`` at the frame's median
   contact depth, stopped by colour steps of ``SIGMA_R``): the haze over a row of trees or a
   barrier has no column seams, the side of a car keeps its edge.
5. **sky:** the ``sky`` mask (:func:`weathergen.depth.sky.sky_mask` of the image when not
   given), above the horizon only, is +inf: the only far region. A column whose road reaches
   the horizon takes its neighbours' scenery above it, ``max_depth_m`` where none is in reach.

Scored against the LiDAR of the shared KITTI drive (20 frames, 1242 x 375, the scan left
unused; ``benchmarks/bench_depth.py``): 6-7 % of the returns read more than twice their depth
or sky, against 44 % for the colour-run prior this replaces; AbsRel 0.39 (was 2.9).

Units: metres and pixels at the image's size. Limits: the road is read from its chroma and
its edges; a cast shadow, a patched road or a crossing whose edges are as strong as a car's
ends the road early (what is behind then reads too near, never too far); the bottom of a
vehicle is its bumper or sill, not its tyres' contact, so vehicles read up to ~20 % (trucks
more) too far; above a near car the scenery reads as near as the farthest thing beside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

from weathergen.camera import Camera
from weathergen.depth.freespace import WORK_WIDTH_PX, free_space
from weathergen.depth.ground import horizon_from_image, road_depth_rows
from weathergen.depth.rowfilter import smooth_rows
from weathergen.depth.sky import sky_mask

KNOWN_HEIGHT_M = 2.5  # metres above its ground contact an upright thing is surely itself (a van)
MAX_HEIGHT_M = 4.0  # metres above its ground contact an upright thing stands (a truck)
SURE_ROAD_M = 2.0  # upright height below the boundary from which the road is sure, metres
SIGMA_R = 0.3  # colour difference (RGB in [0, 1]) that stops the smoothing along a row
SCENERY_WIDTH_M = 2.0  # metres either side of a column whose contact bounds what is above it


def scenery_depth(
    contact_m: np.ndarray, fx: float, max_depth_m: float, width_m: float = SCENERY_WIDTH_M
) -> np.ndarray:
    """Least depth (metres, W) of what stands above the upright things of each column, from
    ``contact_m`` (W: the ground-contact depth of the upright thing of each column, NaN where
    the road reaches the horizon).

    A column's bound is the farthest contact within ``width_m`` of it at that depth (fx width_m
    / z pixels either side, the larger bound winning: a car in front of a barrier does not
    pull the trees behind the barrier forward). The bounds are then smoothed across columns in
    inverse depth (a Gaussian of ``width_m`` at their median depth, normalised over the columns
    that have one), so the haze has no vertical seams and columns without a contact take their
    neighbours'; ``max_depth_m`` where none is in reach. At most ``max_depth_m``."""
    far = np.asarray(contact_m, dtype=np.float64)
    w = far.shape[0]
    bound = np.full(w, -np.inf)
    has = np.isfinite(far) & (far > 0)
    reach = np.where(has, np.ceil(fx * width_m / np.where(has, far, 1.0)), 0).astype(int)
    for c in np.flatnonzero(has):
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


def _smooth_standing(
    image: np.ndarray, inv: np.ndarray, standing: np.ndarray, contact: np.ndarray, fx: float
) -> np.ndarray:
    """:func:`~weathergen.depth.rowfilter.smooth_rows` of the inverse depth ``inv`` of the
    ``standing`` pixels at ``WORK_WIDTH_PX`` columns and every row (the filter runs along the
    rows, so they are not resampled: nothing is mixed across a car's bottom edge), with sigma
    ``SCENERY_WIDTH_M`` at the frame's median contact depth."""
    h, w = inv.shape
    scale = max(1.0, w / WORK_WIDTH_PX)
    size = (max(1, round(w / scale)), h)
    weight = cv2.resize(standing.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    values = cv2.resize((inv * standing).astype(np.float32), size, interpolation=cv2.INTER_AREA)
    with np.errstate(divide="ignore", invalid="ignore"):
        values = np.where(weight > 0, values / weight, 0.0)
    guide = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    sigma = fx / scale * SCENERY_WIDTH_M / float(np.nanmedian(contact))
    out = smooth_rows(values, weight, guide, sigma, SIGMA_R)
    return cv2.resize(out.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


@dataclass(frozen=True)
class StoodUp:
    """The prior's reading of one image (arrays at the image's size)."""

    depth: np.ndarray  # z-depth, float32 metres H x W, +inf = sky
    road: np.ndarray  # bool H x W: the free road below the horizon (flat-road depth there)
    boundary: np.ndarray  # float64 W: free-space boundary row per column (pixels)


def stand_up(
    image: np.ndarray,
    camera: Camera,
    horizon_v: float,
    camera_height_m: float,
    sky: np.ndarray | None = None,
    max_height_m: float = MAX_HEIGHT_M,
    max_depth_m: float = 200.0,
    known_height_m: float = KNOWN_HEIGHT_M,
) -> StoodUp:
    """The obstacle-aware depth of ``image`` (uint8 RGB at the camera's size), its road and
    its free-space boundary; see the module docstring for the model and the units."""
    h, w = image.shape[:2]
    if (h, w) != (camera.height, camera.width):
        raise ValueError(f"image is {w} x {h}, camera is {camera.width} x {camera.height}")
    rows = np.arange(h, dtype=np.float64)[:, None]
    above_horizon = rows < horizon_v
    sky = (sky_mask(image) if sky is None else np.asarray(sky, bool)) & above_horizon
    boundary = free_space(image, camera, horizon_v, camera_height_m)
    z_row = road_depth_rows(camera.fy, h, horizon_v, camera_height_m, max_depth_m)
    reaches = boundary <= np.floor(horizon_v) + 1.0  # the road runs to the horizon
    with np.errstate(divide="ignore"):
        contact = camera.fy * camera_height_m / np.maximum(boundary - horizon_v, 1e-9)
    contact = np.where(reaches, np.nan, np.minimum(contact, max_depth_m))
    road = (rows > boundary[None, :]) & ~above_horizon
    scenery = scenery_depth(contact, camera.fx, max_depth_m)
    # its own contact up to known_height_m, the scenery bound from max_height_m up, and
    # between the two a blend in inverse depth; a column with no contact is all scenery
    own_z = np.where(reaches, max_depth_m, contact)
    rise_m = (boundary[None, :] - rows) * own_z[None, :] / camera.fy
    own = np.clip((max_height_m - rise_m) / (max_height_m - known_height_m), 0.0, 1.0)
    own[:, reaches] = 0.0
    inv = own / own_z[None, :] + (1.0 - own) / scenery[None, :]
    # along the rows, edge-aware: the column-wise depth of what stands on the road spreads
    # along a barrier or a row of trees and stops at the side of a car (its image outline)
    standing = ~road & ~sky
    if np.isfinite(contact).any():
        inv = np.where(standing, _smooth_standing(image, inv, standing, contact, camera.fx), inv)
    depth = np.where(road, z_row[:, None], 1.0 / inv)
    depth[sky] = np.inf
    return StoodUp(depth.astype(np.float32), road, boundary)


def obstacle_aware_depth(
    image: np.ndarray,
    camera: Camera,
    horizon_v: float,
    camera_height_m: float,
    sky: np.ndarray | None = None,
    max_height_m: float = MAX_HEIGHT_M,
    max_depth_m: float = 200.0,
) -> np.ndarray:
    """Stixel-world z-depth (float32 metres, H x W, +inf = sky) of ``image`` (uint8 RGB at the
    camera's size): :func:`stand_up`'s depth."""
    return stand_up(image, camera, horizon_v, camera_height_m, sky, max_height_m, max_depth_m).depth


@dataclass(frozen=True)
class Prior:
    """What :func:`image_prior` read from one image (arrays at the image's size)."""

    depth: np.ndarray  # z-depth, float32 metres H x W, +inf = sky
    road: np.ndarray  # bool H x W: the road the prior is sure of (see image_prior)
    horizon_v: float  # horizon row used, pixels
    horizon_source: str  # "image", "principal point" or "given"
    free: np.ndarray  # bool H x W: all the road below the free-space boundary


def image_prior(
    image: np.ndarray,
    camera: Camera,
    camera_height_m: float,
    horizon_v: float | None = None,
    sky: np.ndarray | None = None,
) -> Prior:
    """:func:`stand_up` of ``image``: its depth and road, the horizon row and its source.

    ``horizon_v`` None: the vanishing point of the image's line segments
    (:func:`weathergen.depth.ground.horizon_from_image`, source ``"image"``), else the
    principal point's row, a level camera's horizon (``"principal point"``); a number is used
    as given (``"given"``).

    ``road`` is the free road the prior is sure of, what a learned depth is fitted on: at least
    ``SURE_ROAD_M`` of upright height below its column's boundary, where a boundary found a
    little too high (a car's bumper read as road) does not reach. Measured on the shared
    KITTI drive with the LiDAR completion as a perfect relative model (``make bench-depth``,
    ``model check``): fitted on all of the road below the boundary (30 % of its returns are
    not ground) the scale came out 0.57 of the true one on average and 0.01 at worst; on the
    sure road AbsRel 0.06 over the drive (19 of 20 frames within a few per cent; on the last
    a near car is half the sure road and the fit is refused).
    """
    if horizon_v is None:
        horizon_v, found = horizon_from_image(image, camera.cy)
        source = "image" if found else "principal point"
    else:
        source = "given"
    stood = stand_up(image, camera, horizon_v, camera_height_m, sky=sky)
    rows = np.arange(camera.height, dtype=np.float64)[:, None]
    gap = SURE_ROAD_M * np.maximum(stood.boundary - horizon_v, 0.0) / camera_height_m
    sure = stood.road & (rows > (stood.boundary + gap)[None, :])
    return Prior(stood.depth, sure, float(horizon_v), source, stood.road)

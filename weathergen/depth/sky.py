"""Sky from image evidence: bright or blue, smooth, open to the top border, never a measured point.

The classic recipe of edge-based sky detection (Laungrungthip et al. 2008; Shen & Wang 2013):
the sky is the part of the frame that

1. has almost no texture: the gradient magnitude of the (slightly blurred) grey image stays below
   ``max_gradient`` (fraction of full scale per pixel),
2. is bright or blue: its brightest channel is at least ``min_brightness``, or blue dominates
   (B > R, B >= G) at a brightness of at least ``min_blue_brightness``,
3. is connected to the top border of the frame (sky is above everything it meets), or is a
   smooth patch in the upper half whose colour matches that sky (sky seen below a wire or an
   overpass); a region open to the top whose colour differs from the sky's median by more than
   ``colour_tolerance`` in any channel is not sky either (the roof of a white tanker), and
4. holds no range measurement: pixels at or next to a LiDAR/stereo point are never sky, and no
   sky lies below the topmost measured point of its column (a measured return is never far).

Components smaller than ``min_area`` of the frame are dropped. Pure function; units are
fractions of full scale and pixels of the given image.
"""

from __future__ import annotations

import cv2
import numpy as np

from weathergen.depth.lidar import topmost_point_rows


def sky_mask(
    image: np.ndarray,
    measured: np.ndarray | None = None,
    max_gradient: float = 0.025,
    min_brightness: float = 0.75,
    min_blue_brightness: float = 0.35,
    min_area: float = 0.002,
    colour_tolerance: float = 0.12,
) -> np.ndarray:
    """Boolean H x W mask of the sky in ``image`` (uint8 RGB, or float RGB in [0, 1]).

    ``measured`` is an optional H x W map of measured depth (> 0 where a LiDAR return or a
    valid disparity lies, 0 elsewhere) at the image's size.
    """
    rgb = image.astype(np.float32)
    if image.dtype == np.uint8:
        np.divide(rgb, np.float32(255.0), out=rgb)  # x / 255 in the converted array
    h, w = rgb.shape[:2]
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    gray = cv2.GaussianBlur(gray, (0, 0), 1.0)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    smooth = cv2.magnitude(gx, gy) < max_gradient
    if image.dtype == np.uint8:
        # on the 8-bit codes: x / 255 is strictly increasing in x, so the comparisons of the
        # [0, 1] values are those of the codes, the thresholds taken to the least code whose
        # value reaches them (the same float32 values as rgb's)
        r, g, b = cv2.split(image)
        value = cv2.max(cv2.max(r, g), b)
        bright = value >= _least_code(min_brightness)
        bluish = value >= _least_code(min_blue_brightness)
        blue = (b > r) & (b >= g) & bluish
        candidate = smooth & (bright | blue)
    else:
        r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
        value = np.maximum(np.maximum(r, g), b)
        blue = (b > r) & (b >= g) & (value >= min_blue_brightness)
        candidate = smooth & ((value >= min_brightness) | blue)
    if measured is not None:
        candidate &= _unmeasured(np.asarray(measured) > 0, h, w)
    # the rows below the lowest candidate hold no component: label the rows above it alone
    rows = np.flatnonzero(candidate.any(axis=1))
    if not rows.size:
        return np.zeros((h, w), bool)
    candidate = candidate[: rows[-1] + 1]
    n, labels, area, lower = _components(candidate, h // 2)
    open_top = np.zeros(n, bool)
    open_top[np.unique(labels[0][candidate[0]])] = True
    open_top[0] = False
    open_top &= area >= min_area * h * w
    if not open_top.any():
        return np.zeros((h, w), bool)
    detached_ok = (area >= 0.25 * min_area * h * w) & (lower == 0)
    wanted = open_top | detached_ok
    wanted[0] = False
    # the leading rows the components that can be sky span: every later pass reads those
    span = int(np.flatnonzero(wanted.take(labels).any(axis=1))[-1]) + 1
    lab = labels[:span]
    # the colour of the components that can be sky only (the others are dropped whatever
    # their colour): the same sums, pixel by pixel in raster order, for those
    colour = _component_colours(rgb[:span], lab, n, wanted)
    # every 7th pixel of the open sky in raster order, gathered alone (flat indices into the
    # leading rows are those of the whole frame)
    sample = np.flatnonzero(open_top.take(lab))[::7]
    sky_colour = np.median(rgb.reshape(-1, 3)[sample], axis=0)
    close = np.abs(colour - sky_colour).max(axis=1) <= colour_tolerance
    keep = close & wanted
    keep[0] = False
    out = np.zeros((h, w), bool)
    out[:span] = keep.take(lab)
    return out


def _unmeasured(has: np.ndarray, h: int, w: int) -> np.ndarray:
    """Bool H x W: neither at or next to a measured point (``has``, bool H x W) nor below the
    topmost point of its column (the least row among the column's points)."""
    if has.shape != (h, w):
        raise ValueError(f"measured depth is {has.shape}, image is {h} x {w}")
    near_point = cv2.dilate(has.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
    top = topmost_point_rows(has).astype(np.int32)  # h where a column has no point
    return ~near_point & (np.arange(h, dtype=np.int32)[:, None] < top[None, :])


def _components(candidate: np.ndarray, half: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """The 8-connected components of ``candidate`` (bool): their number n (the background,
    label 0, included), the int32 labels, each one's area and its pixels in rows ``half``
    and below (int64, n each).

    The sky mask depends on the components, not on their numbering (areas, colours and the
    raster-order sample are per pixel): Grana's block labelling (BBDT), OpenCV's fastest
    here, and the areas counted over the rows above and below ``half`` (OpenCV's statistics
    took four times the labelling)."""
    n, labels = cv2.connectedComponentsWithAlgorithm(
        candidate.view(np.uint8), 8, cv2.CV_32S, cv2.CCL_BBDT
    )
    labels = np.asarray(labels, np.int32)
    lower = np.bincount(labels[half:].ravel(), minlength=n)
    return n, labels, np.bincount(labels[:half].ravel(), minlength=n) + lower, lower


def _least_code(threshold: float) -> int:
    """The least 8-bit code x whose value x / 255 (float32, as sky_mask's rgb) is at least
    ``threshold``; 256 (no code) above 1."""
    codes = np.arange(256, dtype=np.float32) / 255.0
    reach = codes >= threshold
    return int(np.argmax(reach)) if reach.any() else 256


def _component_colours(
    rgb: np.ndarray, labels: np.ndarray, n: int, wanted: np.ndarray | None = None
) -> np.ndarray:
    """Mean RGB of each connected component (n x 3; row 0, the background, is not computed),
    or only of the ``wanted`` ones (bool, n; the others' rows are 0)."""
    # np.take: wanted[labels]'s values in half its time
    inside = labels > 0 if wanted is None else wanted.take(labels)
    lab = labels[inside]
    # rgb[inside]'s rows (raster order) without its slow 2-D mask over a 3-D array
    pixels = np.compress(inside.reshape(-1), rgb.reshape(-1, rgb.shape[-1]), axis=0)
    count = np.maximum(np.bincount(lab, minlength=n), 1)
    return np.stack([np.bincount(lab, pixels[:, c], minlength=n) / count for c in range(3)], 1)

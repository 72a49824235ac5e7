"""Depth from a rectified stereo pair (OpenCV semi-global matching) and its fusion with LiDAR.

Units: focal length and disparity in pixels, baseline and depth in metres. z = f B / d.
KITTI's colour pair (image_02 left, image_03 right) is rectified with B ~ 0.54 m
(0.532 m from P_rect_02 / P_rect_03 of 2011_09_26) and f ~ 721.5 px at 1242 x 375.
"""

from __future__ import annotations

import cv2
import numpy as np

from weathergen.depth.lidar import fill_nearest, top_return_rows


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def stereo_disparity(
    left_rgb: np.ndarray,
    right_rgb: np.ndarray,
    num_disparities: int = 128,
    block_size: int = 5,
    reference: str = "left",
    min_texture: float = 10.0,
) -> np.ndarray:
    """Disparity (float32 pixels, <= 0 = invalid) of a rectified pair, in the reference view.

    ``reference`` = "left" gives d = x_left - x_right at each left pixel, "right" the same
    disparity at each right pixel (computed on the mirrored pair). The reference image is
    padded by ``num_disparities`` columns (edge replicated) so that its border columns are
    matched too where the scene is far enough. Pixels whose texture (mean absolute horizontal
    Sobel response over 9 x 9 pixels, grey levels) is below ``min_texture`` are invalid: there
    semi-global matching only propagates guesses (clear sky measures ~4-7, asphalt ~25-60).
    """
    if reference not in ("left", "right"):
        raise ValueError(f"reference must be 'left' or 'right', got {reference!r}")
    if left_rgb.shape != right_rgb.shape:
        raise ValueError(f"stereo images differ in size: {left_rgb.shape} vs {right_rgb.shape}")
    num_disparities = max(16, int(np.ceil(num_disparities / 16)) * 16)
    a, b = _gray(left_rgb), _gray(right_rgb)
    if reference == "right":
        a, b = cv2.flip(b, 1), cv2.flip(a, 1)
    pad = num_disparities
    a = cv2.copyMakeBorder(a, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    b = cv2.copyMakeBorder(b, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    matcher = cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=num_disparities,
        blockSize=block_size,
        P1=8 * block_size * block_size,
        P2=32 * block_size * block_size,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disp: np.ndarray = matcher.compute(a, b)[:, pad:].astype(np.float32) / 16.0
    if min_texture > 0:
        gx = cv2.Sobel(a[:, pad:], cv2.CV_32F, 1, 0, ksize=3)
        texture = cv2.blur(np.abs(gx), (9, 9))
        disp[texture < min_texture] = -1.0
    if reference == "right":
        disp = cv2.flip(disp, 1)
    return disp


def stereo_depth(
    left_rgb: np.ndarray,
    right_rgb: np.ndarray,
    fx_px: float,
    baseline_m: float = 0.54,
    num_disparities: int = 128,
    block_size: int = 5,
    reference: str = "left",
    min_texture: float = 10.0,
) -> np.ndarray:
    """Sparse z-depth (float32 metres, 0 = invalid) of a rectified pair: z = fx B / disparity.

    ``fx_px`` is the focal length in pixels at the images' size. The nearest measurable depth
    is fx B / ``num_disparities`` (3.0 m for KITTI at 1242 x 375 with 128 disparities).
    """
    disp = stereo_disparity(
        left_rgb, right_rgb, num_disparities, block_size, reference, min_texture
    )
    valid = disp > 0
    depth = np.zeros(disp.shape, dtype=np.float32)
    depth[valid] = np.float32(fx_px * baseline_m) / disp[valid]
    return depth


def densify_stereo(
    depth: np.ndarray,
    max_depth_m: float = 120.0,
    min_sky_width_px: int | None = None,
    sky: np.ndarray | None = None,
) -> np.ndarray:
    """Dense z-depth (float32 metres, +inf far) from a stereo depth map (0 = invalid).

    With a ``sky`` mask (:func:`weathergen.depth.sky.sky_mask`) the sky alone is far; every
    other invalid pixel (the unmatched border, occlusions, textureless road) takes the nearest
    valid depth, and valid depth beyond ``max_depth_m`` is capped there: an invalid border is
    never far. Without a mask, sky is guessed from the disparity alone: every invalid pixel above
    the first valid pixel of its column (the profile median-smoothed across columns,
    :func:`~weathergen.depth.lidar.top_return_rows`), plus the parts of invalid regions
    connected to the top row that contain a square of ``min_sky_width_px`` (default W / 32);
    other holes take the nearest valid depth and depth beyond ``max_depth_m`` is far.
    """
    depth = np.asarray(depth, dtype=np.float32)
    invalid = ~(depth > 0)
    if sky is not None:
        if sky.shape != depth.shape:
            raise ValueError(f"sky mask is {sky.shape}, depth is {depth.shape}")
        out = np.minimum(depth, np.float32(max_depth_m))
        holes = invalid & ~sky
        if invalid.all():
            out[holes] = np.float32(max_depth_m)
        elif holes.any():
            out = fill_nearest(out, invalid, holes)
        out[sky] = np.inf
        return out
    out = np.where(depth > max_depth_m, np.float32(np.inf), depth)
    if not invalid.any():
        return out
    h, w = depth.shape
    above = np.arange(h)[:, None] < top_return_rows(depth)[None, :]
    _, labels = cv2.connectedComponents(invalid.view(np.uint8), connectivity=4)
    touching = np.unique(labels[0][invalid[0]])
    open_to_top = np.isin(labels, touching) & invalid
    width = min_sky_width_px if min_sky_width_px is not None else max(3, w // 32)
    wide = cv2.morphologyEx(
        open_to_top.view(np.uint8), cv2.MORPH_OPEN, np.ones((width, width), np.uint8)
    ).view(bool)
    sky = invalid & (above | wide)
    out[sky] = np.inf
    holes = invalid & ~sky
    if holes.any():
        out = fill_nearest(out, ~(depth > 0), holes)
    return out

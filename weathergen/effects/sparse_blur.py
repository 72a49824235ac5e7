"""Blurring a sparse layer only where it is not zero (the lens-drop layer: a few % of a frame).

A Gaussian blur of a layer that is zero outside a few small areas is zero outside those areas
grown by the blur's reach. :func:`support_boxes` covers them with disjoint boxes whose sides lie
on the frame's edges or at least the reach away from every nonzero pixel inside: past a box's
side the blur of its crop then sees zeros (its border reflects zeros), as the blur of the whole
frame does, so inside the box both give the same values, and outside every box the blur of the
whole frame is zero. Box sides lie on even pixels or the frame's edges, so a 2 x 2 area
downsampling of a crop sees the frame's own pixel pairs; a box on the frame's right edge starts
at a multiple of :data:`EDGE_ALIGN_PX`, so OpenCV's vector loops end where they end on the
whole frame (their scalar tail rounds differently: with a crop of another width the last
columns, which hold drops there, differ in their last bits).
"""

from __future__ import annotations

import cv2
import numpy as np

TILE_PX = 4  # the grid the blobs are found on (px, even)
EDGE_ALIGN_PX = 64  # a box on the frame's right edge starts at a multiple of this (px)


def blur_reach_px(sigma: float) -> int:
    """How far (px) the drop layer's defocus of blur ``sigma`` (px) carries a pixel's value,
    with a pixel to spare: OpenCV's float Gaussian kernel has radius ~4 sigma; at sigma >= 3
    the blur runs at half resolution between a 2 x 2 area downsampling and a bilinear
    upsampling (:func:`weathergen.effects.drops._defocus`)."""
    if sigma < 0.3:
        return 0
    if sigma < 3.0:
        return int(np.ceil(4.0 * sigma)) + 2
    return 2 * (int(np.ceil(4.0 * sigma / 2.0)) + 3)


def support_boxes(
    flat: np.ndarray, shape: tuple[int, int], reach_px: int, crowded: float = np.inf
) -> list[tuple[int, int, int, int]]:
    """Disjoint boxes (y0, y1, x0, x1) of an H x W frame (``shape``) holding every pixel of
    ``flat`` (flat indices), with their sides on the frame's edges or at least ``reach_px``
    from each of those pixels inside them (none if ``flat`` is empty); the whole frame, one
    box, when the blobs' boxes add up to more than ``crowded`` frames (before merging).

    The pixels' blobs are found on a grid of :data:`TILE_PX` cells; each blob's box is grown
    by the reach, its sides put on even pixels (a box on the right edge starting at a multiple
    of :data:`EDGE_ALIGN_PX`), and overlapping boxes are merged.

    >>> support_boxes(np.array([5 * 100 + 7]), (40, 100), 3)  # one pixel (5, 7) in 40 x 100
    [(0, 12, 0, 12)]
    >>> two = np.array([5 * 100 + 7, 30 * 100 + 90])  # and (30, 90)
    >>> support_boxes(two, (40, 100), 20)
    [(0, 28, 0, 28), (8, 40, 64, 100)]
    >>> support_boxes(two, (40, 100), 45)  # grown until they overlap: one box
    [(0, 40, 0, 100)]
    """
    h, w = shape
    if flat.size == 0:
        return []
    t = TILE_PX
    cells = np.zeros((-(-h // t), -(-w // t)), np.uint8)
    cells[flat // w // t, flat % w // t] = 1
    _, _, stats, _ = cv2.connectedComponentsWithStats(cells, connectivity=8)
    boxes = []
    for x, y, bw, bh in stats[1:, :4].tolist():
        y0, x0 = max(0, y * t - reach_px) // 2 * 2, max(0, x * t - reach_px) // 2 * 2
        y1 = min(h, -(-((y + bh) * t + reach_px) // 2) * 2)
        x1 = min(w, -(-((x + bw) * t + reach_px) // 2) * 2)
        boxes.append((y0, y1, x0, x1))
    if sum((y1 - y0) * (x1 - x0) for y0, y1, x0, x1 in boxes) > crowded * h * w:
        return [(0, h, 0, w)]
    while True:
        boxes = _disjoint(boxes)
        aligned = [
            (y0, y1, x0 if x1 < w else x0 // EDGE_ALIGN_PX * EDGE_ALIGN_PX, x1)
            for y0, y1, x0, x1 in boxes
        ]
        if aligned == boxes:
            return boxes
        boxes = aligned


def _disjoint(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Replace overlapping boxes (y0, y1, x0, x1; none empty) by their bounding box until none
    overlap: each group of boxes linked by overlaps becomes its bounding box, again until
    every box overlaps only itself.

    >>> _disjoint([(0, 4, 0, 4), (10, 12, 0, 2), (2, 11, 3, 5), (20, 22, 20, 22)])
    [(0, 12, 0, 5), (20, 22, 20, 22)]
    """
    b = np.array(boxes, np.int64).reshape(-1, 4)
    while True:
        y0, y1, x0, x1 = b.T
        hit = (y0[:, None] < y1) & (y0 < y1[:, None]) & (x0[:, None] < x1) & (x0 < x1[:, None])
        if hit.sum() == len(b):  # the diagonal only
            return [(int(r[0]), int(r[1]), int(r[2]), int(r[3])) for r in b]
        label = np.arange(len(b))
        while True:  # each box takes the least label it overlaps: its group's least
            least = np.where(hit, label, len(b)).min(axis=1)
            if np.array_equal(least, label):
                break
            label = least
        _, group = np.unique(label, return_inverse=True)
        merged = np.empty((group.max() + 1, 4), np.int64)
        for col, pick in ((0, np.minimum), (1, np.maximum), (2, np.minimum), (3, np.maximum)):
            merged[:, col] = b[np.unique(group, return_index=True)[1], col]
            pick.at(merged[:, col], group, b[:, col])
        b = merged

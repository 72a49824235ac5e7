"""Object labels as frames and shards carry them: one structured row per object.

The shard format's ``boxes`` table (:mod:`weathergen.shards`) and what the dataset adapters
fill; a leaf module, so that the shard format need not import :mod:`weathergen.datasets`.

Fields (KITTI object-benchmark conventions): ``type`` class name (ASCII, e.g. ``Car``,
``Pedestrian``, ``DontCare``); ``truncated`` 0..1 (fraction outside the image); ``occluded``
0 visible .. 3 unknown; ``alpha`` observation angle (radians, -pi..pi); ``bbox`` 2D box
x1, y1, x2, y2 in pixels of the frame it belongs to (continuous coordinates, the top-left
corner of the image is 0, 0); ``dimensions`` 3D height, width, length (metres); ``location``
bottom centre x, y, z in the rectified reference camera (metres); ``rotation_y`` yaw about the
camera's y axis (radians). Shards add ``clean_index``, the clean frame a row belongs to.
Resizing an image scales ``bbox`` only: the 3D box is in metres and stays as it is.
"""

from __future__ import annotations

import numpy as np

TYPE_CHARS = 16
BOX_DTYPE = np.dtype(
    [
        ("clean_index", "<i8"),
        ("type", f"S{TYPE_CHARS}"),
        ("truncated", "<f4"),
        ("occluded", "<i1"),
        ("alpha", "<f4"),
        ("bbox", "<f4", (4,)),
        ("dimensions", "<f4", (3,)),
        ("location", "<f4", (3,)),
        ("rotation_y", "<f4"),
    ]
)


def scale_boxes(boxes: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """A copy of ``boxes`` (BOX_DTYPE) with ``bbox`` x scaled by ``sx`` and y by ``sy``."""
    out = np.array(boxes, dtype=BOX_DTYPE, copy=True)
    out["bbox"] *= np.array([sx, sy, sx, sy], np.float32)
    return out

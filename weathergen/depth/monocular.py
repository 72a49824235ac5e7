"""Depth for frames without a scan (TuSimple, folders, KITTI without LiDAR): one entry point.

:func:`monocular_depth` runs the image's ground prior (:func:`weathergen.depth.stixels.image_prior`)
and returns its depth with the record of where it came from, the ``Frame.extra`` entries every
adapter stores: ``depth_source`` (``"prior"``), ``horizon_v`` (pixels) and ``horizon_source``.
Units: metres and pixels at the image's size; +inf is the sky.
"""

from __future__ import annotations

import numpy as np

from weathergen.camera import Camera
from weathergen.depth.sky import sky_mask
from weathergen.depth.stixels import image_prior


def monocular_depth(
    image: np.ndarray,
    camera: Camera,
    camera_height_m: float,
    horizon_v: float | None = None,
    sky: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Z-depth (float32 metres H x W, +inf = sky) of ``image`` (uint8 RGB at the camera's
    size) and its record (``depth_source``, ``horizon_v``, ``horizon_source``).

    ``horizon_v`` None: found in the image (see :func:`image_prior`); ``sky`` None: the
    image's :func:`~weathergen.depth.sky.sky_mask`.
    """
    if sky is None:
        sky = sky_mask(image)
    prior = image_prior(image, camera, camera_height_m, horizon_v, sky=sky)
    extra = {
        "depth_source": "prior",
        "horizon_v": prior.horizon_v,
        "horizon_source": prior.horizon_source,
    }
    return prior.depth, extra

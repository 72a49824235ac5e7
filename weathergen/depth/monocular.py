"""Depth for frames without a scan (TuSimple, folders, KITTI without LiDAR): one entry point.

:func:`monocular_depth` runs the image's ground prior (:func:`weathergen.depth.stixels.image_prior`)
and returns its depth with the record of where it came from, the ``Frame.extra`` entries every
adapter stores: ``depth_source`` (``"prior"``, or ``"model"``), ``horizon_v`` (pixels) and
``horizon_source``. With a learned depth model
(:class:`weathergen.depth.learned.DepthModel`) the depth is the model's, fitted to the prior's
road (:func:`~weathergen.depth.learned.align_to_ground`), and the record adds the fit
(``depth_model_kind``, ``depth_model_scale``, ``depth_model_shift``,
``depth_model_residual``). Units: metres and pixels at the image's size; +inf is the sky.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from weathergen.camera import Camera
from weathergen.depth.learned import AlignmentError, DepthModel, align_to_ground
from weathergen.depth.sky import sky_mask
from weathergen.depth.stixels import image_prior

log = logging.getLogger(__name__)


def monocular_depth(
    image: np.ndarray,
    camera: Camera,
    camera_height_m: float,
    horizon_v: float | None = None,
    sky: np.ndarray | None = None,
    model: DepthModel | None = None,
) -> tuple[np.ndarray, dict]:
    """Z-depth (float32 metres H x W, +inf = sky) of ``image`` (uint8 RGB at the camera's
    size) and its record (``depth_source``, ``horizon_v``, ``horizon_source``).

    ``horizon_v`` None: found in the image (see :func:`image_prior`); ``sky`` None: the
    image's :func:`~weathergen.depth.sky.sky_mask`. ``model``: the network's depth in metres,
    fitted on the prior's road (``depth_source`` ``"model"`` and the fit's record); the
    prior's sky (its +inf, above the horizon) stays +inf. Where the fit fails (too little
    road in view, a non-positive scale, a fit that explains too little of the road) the frame
    keeps the prior's depth, with a warning: ``depth_source`` ``"prior"``,
    ``depth_model_error`` the message, ``depth_model_fallback`` its one-word reason (kept in
    the shards), and the scale, shift and residual NaN.
    """
    if sky is None:
        sky = sky_mask(image)
    prior = image_prior(image, camera, camera_height_m, horizon_v, sky=sky)
    extra: dict = {
        "depth_source": "prior",
        "horizon_v": prior.horizon_v,
        "horizon_source": prior.horizon_source,
    }
    if model is None:
        return prior.depth, extra
    prediction = model.predict(image)
    far = np.isinf(prior.depth)  # the prior's sky: above the horizon only
    try:
        depth, fit = align_to_ground(prediction, model.kind, prior.depth, prior.road, far)
    except AlignmentError as err:
        log.warning("%s: %s; this frame keeps the ground prior's depth", model.path, err)
        extra.update(
            depth_model_kind=model.kind,
            depth_model_scale=math.nan,
            depth_model_shift=math.nan,
            depth_model_residual=math.nan,
            depth_model_error=str(err),
            depth_model_fallback=err.reason,
        )
        return prior.depth, extra
    extra["depth_source"] = "model"
    extra.update(fit)
    return depth, extra

"""Enhancement networks with a small registry: ``build(name, **kw)``, ``list_models()``.

Registered: ``ours71``, ``ours33`` (the paper's recursive HarDNet-style enhancer), ``prenet``,
``rescan``, ``deraindrop`` (the three baselines of Tables 2-4), each with its ``ModelInfo``
(``model_info(name)``: input and pad multiple, pad border, default loss, streamable, default lr).
Every model maps N x 3 x H x W in [0, 1] to the same shape (H, W multiples of its
``input_multiple``: 4 for deraindrop, any size for the others), and has
``forward(x, return_all=False)`` and ``forward_features(x)`` (a NamedTuple with at least
``image``, ``stage_outputs``, ``features``).
"""

from . import deraindrop, ours, prenet, rescan  # noqa: F401  (register the models)
from .common import EnhanceOutput
from .deraindrop import DeRaindropDiscriminator, DeRaindropGenerator
from .ours import OursNet
from .prenet import PReNet
from .registry import (
    ModelInfo,
    build,
    frame_padding,
    list_models,
    load_weights,
    model_info,
    pad_for,
    pin_kwargs,
    register,
    stored_kwargs,
)
from .rescan import RESCAN

__all__ = [
    "RESCAN",
    "DeRaindropDiscriminator",
    "DeRaindropGenerator",
    "EnhanceOutput",
    "ModelInfo",
    "OursNet",
    "PReNet",
    "build",
    "frame_padding",
    "list_models",
    "load_weights",
    "model_info",
    "pad_for",
    "pin_kwargs",
    "register",
    "stored_kwargs",
]

"""Enhancement networks with a small registry: ``build(name, **kw)``, ``list_models()``.

Registered: ``ours71``, ``ours33`` (the paper's recursive HarDNet-style enhancer), ``prenet``,
``rescan``, ``deraindrop`` (the three baselines of Tables 2-4).  Every model maps N x 3 x H x W in
[0, 1] to the same shape (H, W multiples of 4), and has ``forward(x, return_all=False)`` and
``forward_features(x)`` (a NamedTuple with at least ``image``, ``stage_outputs``, ``features``).
"""

from . import deraindrop, ours, prenet, rescan  # noqa: F401  (register the models)
from .common import EnhanceOutput
from .deraindrop import DeRaindropDiscriminator, DeRaindropGenerator
from .ours import OursNet
from .prenet import PReNet
from .registry import build, list_models, load_weights, pin_kwargs, register, stored_kwargs
from .rescan import RESCAN

__all__ = [
    "RESCAN",
    "DeRaindropDiscriminator",
    "DeRaindropGenerator",
    "EnhanceOutput",
    "OursNet",
    "PReNet",
    "build",
    "list_models",
    "load_weights",
    "pin_kwargs",
    "register",
    "stored_kwargs",
]

"""Small pieces shared by the enhancement models (no state)."""

from __future__ import annotations

from typing import NamedTuple

from torch import Tensor


class EnhanceOutput(NamedTuple):
    """What ``model.forward_features(x)`` returns for the recursive enhancers.

    image: the final estimate, N x 3 x H x W (what ``model(x)`` returns).
    stage_outputs: the per-stage / per-iteration estimates, last one == image
        (what ``model(x, return_all=True)`` returns).
    features: f_en_last, the last feature map before the final output convolution
        (of the final stage), N x C x H x W; the task-driven FIE loss reads it.
    """

    image: Tensor
    stage_outputs: list[Tensor]
    features: Tensor

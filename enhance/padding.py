"""Padding a network input at the bottom / right to a multiple of some pixels, and cropping the
output back: the one implementation evaluation, inference and the task tables use (each model's
multiple and border mode: :func:`enhance.models.model_info`, :func:`enhance.models.pad_for`)."""

from __future__ import annotations

from torch import Tensor
from torch.nn import functional as F

PAD_MODES = ("reflect", "replicate")


def round_up(n: int, multiple: int) -> int:
    """Smallest multiple of ``multiple`` that is >= ``n``."""
    return -(-n // multiple) * multiple


def pad_to_multiple(
    x: Tensor, multiple: int, mode: str = "reflect"
) -> tuple[Tensor, tuple[int, int]]:
    """(N x C x H x W padded at the bottom / right to multiples of ``multiple`` px, (H, W)).

    ``mode``: 'reflect' (edge replication where a side is too short to reflect, H or W <= its
    pad) or 'replicate'.  A frame already on the multiple is returned as it is."""
    if mode not in PAD_MODES:
        raise ValueError(f"pad mode must be one of {', '.join(PAD_MODES)}, got {mode!r}")
    h, w = x.shape[-2:]
    ph, pw = round_up(h, multiple) - h, round_up(w, multiple) - w
    if ph or pw:
        too_short = ph >= h or pw >= w
        x = F.pad(x, (0, pw, 0, ph), mode="replicate" if too_short else mode)
    return x, (h, w)


def crop_back(y: Tensor, size: tuple[int, int]) -> Tensor:
    """The top-left ``size`` = (H, W) px of N x C x H' x W' ``y``: a padded frame's output
    cropped to the input's size."""
    h, w = size
    return y[..., :h, :w]

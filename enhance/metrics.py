"""PSNR and SSIM as the paper reports them (8-bit RGB images, data range 255).

SSIM is Wang et al. 2004 with an 11 x 11 Gaussian window, sigma 1.5, K1 = 0.01, K2 = 0.03,
computed per RGB channel on the valid (unpadded) area and averaged: the maintained
``pytorch_msssim.ssim`` implementation.  It agrees with
``skimage.metrics.structural_similarity(a, b, channel_axis=-1, gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=255)`` to ~1e-5 (tests/test_metrics.py).
PSNR = 10 log10(255^2 / MSE) over all pixels and channels of an image (inf when identical; the
evaluation caps it at 100 dB).  Both take uint8 (or float 0-255) images, N x 3 x H x W tensors or
H x W x 3 arrays, and score each image separately.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

DATA_RANGE = 255.0
PSNR_CAP = 100.0


def _as_nchw(img) -> Tensor:
    """H x W x 3 array / 3 x H x W / N x 3 x H x W tensor -> float64 N x 3 x H x W (0-255)."""
    if isinstance(img, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(img))
        if t.ndim == 3:
            t = t.permute(2, 0, 1)
        elif t.ndim == 4:
            t = t.permute(0, 3, 1, 2)
    else:
        t = img
    if t.ndim == 3:
        t = t[None]
    if t.ndim != 4:
        raise ValueError(f"expected an image or a batch of images, got shape {tuple(t.shape)}")
    return t.detach().to(torch.float64)


def psnr(a, b, data_range: float = DATA_RANGE) -> Tensor:
    """Per-image PSNR (dB), shape N; capped at PSNR_CAP for identical images."""
    x, y = _as_nchw(a), _as_nchw(b)
    mse = ((x - y) ** 2).flatten(1).mean(1)
    out = 10.0 * torch.log10(data_range**2 / mse.clamp_min(1e-300))
    return out.clamp(max=PSNR_CAP)


def ssim(a, b, data_range: float = DATA_RANGE) -> Tensor:
    """Per-image SSIM (Gaussian 11, sigma 1.5, mean over RGB), shape N."""
    from pytorch_msssim import ssim as _ssim

    x, y = _as_nchw(a), _as_nchw(b)
    if min(x.shape[-2:]) < 11:
        raise ValueError(f"SSIM needs images of at least 11 x 11, got {tuple(x.shape[-2:])}")
    return _ssim(x, y, data_range=data_range, size_average=False, win_size=11, win_sigma=1.5)


def psnr_ssim(a, b) -> tuple[float, float]:
    """(PSNR, SSIM) of one image pair."""
    return float(psnr(a, b)[0]), float(ssim(a, b)[0])


class MeanMeter:
    """Running mean of per-image scores."""

    def __init__(self):
        self.total, self.n = 0.0, 0

    def add(self, values) -> None:
        for v in np.atleast_1d(np.asarray(values, dtype=np.float64)):
            if math.isfinite(v):
                self.total += float(v)
                self.n += 1

    @property
    def mean(self) -> float:
        return self.total / self.n if self.n else float("nan")

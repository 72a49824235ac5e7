"""Haze from the atmospheric scattering model (McCartney 1976; Narasimhan & Nayar 2000).

I(x) = J(x) t(x) + A (1 - t(x)),  t(x) = exp(-beta * l(x)), with l the distance along the
viewing ray in metres, beta the scattering (extinction) coefficient in 1/m and A the
atmospheric light as a fraction of full scale. Pixels with no depth (sky) are far: t = 0.

The transmission can be refined edge-aware with a guided filter guided by the clean image
(He et al. 2013), as Foggy Cityscapes does (window 41, eps 1e-3), so that coarse or densified
depth does not leave blocks in the haze.
"""

from __future__ import annotations

import cv2
import numpy as np

from weathergen.effects.util import cv_scalar, exp_in_place, expand3, to_float, to_uint8, toward

MOR_CONTRAST = 0.05  # the 5 % contrast threshold of the meteorological optical range


def visibility_m(beta: float) -> float:
    """Meteorological optical range (metres) for extinction ``beta`` (1/m): ln(20) / beta.

    >>> round(visibility_m(0.01), 1)  # beta 0.01 / m: 5 % contrast left at ~300 m
    299.6
    """
    return float(np.log(1.0 / MOR_CONTRAST) / beta) if beta > 0 else float("inf")


def beta_from_visibility(mor_m: float) -> float:
    """Extinction coefficient (1/m) that gives a meteorological optical range of ``mor_m``.

    >>> round(beta_from_visibility(300.0), 5)  # MOR 300 m
    0.00999
    """
    return float(np.log(1.0 / MOR_CONTRAST) / mor_m)


def transmission(distance_m: np.ndarray, beta: float) -> np.ndarray:
    """t = exp(-beta * l) for ray distances ``distance_m`` (metres, +inf = far -> t = 0).

    >>> transmission(np.array([0.0, 100.0, np.inf]), beta=0.01).round(4)  # 0 m, 100 m, sky
    array([1.    , 0.3679, 0.    ])
    """
    d = np.asarray(distance_m)
    if d.dtype == np.float64:
        t = np.multiply(d, -beta)
        return np.exp(t, out=t)
    return exp_in_place(np.multiply(d.astype(np.float32, copy=False), np.float32(-beta)))


class GuidedFilter:
    """Fast guided filter (He & Sun 2015) with the guide's statistics computed once.

    ``guide`` is an RGB uint8 or float image; it is reduced to luminance in [0, 1]. ``radius``
    is half the window in pixels at full resolution, ``eps`` the regulariser, ``subsample``
    the factor at which the box statistics are computed (1 = the exact guided filter).
    Filtering several inputs with one guide (e.g. the transmissions of several haze draws)
    reuses the guide's mean and variance.
    """

    def __init__(self, guide: np.ndarray, radius: int = 20, eps: float = 1e-3, subsample: int = 2):
        g = np.asarray(guide)
        if g.ndim == 3:
            g = cv2.cvtColor(g, cv2.COLOR_RGB2GRAY)
        g = g.astype(np.float32)
        if np.asarray(guide).dtype == np.uint8:
            g *= np.float32(1.0 / 255.0)
        self.full = g
        self.shape = g.shape
        self.s = max(1, int(subsample))
        small = self._down(g)
        self.r = max(1, int(round(radius / self.s)))
        self.eps = np.float32(eps)
        self.guide_small = small
        self.mean_i = self._box(small)
        self.var_i = self._box(small * small) - self.mean_i * self.mean_i

    def _down(self, x: np.ndarray) -> np.ndarray:
        if self.s == 1:
            return x
        h, w = self.shape
        return cv2.resize(x, (w // self.s, h // self.s), interpolation=cv2.INTER_AREA)

    def _box(self, x: np.ndarray) -> np.ndarray:
        k = 2 * self.r + 1
        return cv2.boxFilter(x, -1, (k, k), borderType=cv2.BORDER_REFLECT)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Filter a single-channel float image ``p`` of the guide's size."""
        p_small = self._down(np.asarray(p, dtype=np.float32))
        mean_p = self._box(p_small)
        cov_ip = self._box(self.guide_small * p_small) - self.mean_i * mean_p
        a = cov_ip / (self.var_i + self.eps)
        b = mean_p - a * self.mean_i
        mean_a, mean_b = self._box(a), self._box(b)
        if self.s > 1:
            h, w = self.shape
            mean_a = cv2.resize(mean_a, (w, h), interpolation=cv2.INTER_LINEAR)
            mean_b = cv2.resize(mean_b, (w, h), interpolation=cv2.INTER_LINEAR)
        return mean_a * self.full + mean_b


def haze(
    image: np.ndarray,
    distance_m: np.ndarray,
    beta: float,
    airlight: float | tuple[float, float, float] | np.ndarray,
    refine: GuidedFilter | None = None,
) -> np.ndarray:
    """Apply I = J t + A (1 - t), t = exp(-beta * l).

    ``image``: H x W x 3 RGB. Float input is used as given (A in the same units, typically
    [0, 1]) and the result is exact to the formula; uint8 input is scaled to [0, 1], hazed and
    rounded back to uint8. ``distance_m``: H x W ray distance in metres (+inf = far).
    ``beta``: extinction in 1/m. ``airlight``: scalar or RGB triple (fraction of full scale).
    ``refine``: optional :class:`GuidedFilter` applied to t (edge-aware transmission).

    >>> grey = np.full((1, 3, 3), 0.2, np.float32)  # J = 0.2 at 0 m, 100 m and the sky
    >>> distance = np.array([[0.0, 100.0, np.inf]])
    >>> haze(grey, distance, beta=0.01, airlight=0.9)[0, :, 0].round(4)  # 0.2 t + 0.9 (1 - t)
    array([0.2   , 0.6425, 0.9   ], dtype=float32)
    """
    if image.dtype == np.uint8:
        return to_uint8(haze(to_float(image), distance_m, beta, airlight, refine))
    j = np.asarray(image)
    t = transmission(distance_m, beta)
    if refine is not None:
        t = np.clip(refine(t), 0.0, 1.0)
    if j.dtype == np.float32:
        return toward(j, cv_scalar(airlight), expand3(t))
    a = np.asarray(airlight, dtype=j.dtype)
    t3 = t.astype(j.dtype)[..., None]
    return j * t3 + a * (1 - t3)


def rain_extinction(rain_rate_mm_h: float) -> float:
    """Extinction coefficient of rain in 1/m (Weber 2015): beta = 0.312 R^0.67 per km.

    >>> round(rain_extinction(25.0) * 1000, 3)  # heavy rain, 25 mm/h: per km
    2.696
    """
    return 0.312e-3 * float(rain_rate_mm_h) ** 0.67 if rain_rate_mm_h > 0 else 0.0


def estimate_airlight(image: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
    """Atmospheric light (RGB, fraction of full scale) of a frame from its sky, or its haze.

    The mean colour of the sky (pixels at +inf distance) where it covers at least 0.5 % of the
    frame; otherwise the mean colour of the brightest 0.1 % of the dark channel (He et al.,
    CVPR 2009, as Foggy Cityscapes estimates A). ``image`` uint8 or float RGB in [0, 1].
    """
    img = to_float(image)
    sky = np.isposinf(np.asarray(distance_m))
    if np.count_nonzero(sky) / sky.size >= 0.005:
        if sky.shape != img.shape[:2]:
            raise ValueError(f"distance map {sky.shape} does not match image {img.shape[:2]}")
        # the sky's pixels in raster order, as img[sky] gathers them, in a tenth of its time
        pixels = np.compress(sky.reshape(-1), img.reshape(-1, img.shape[-1]), axis=0)
        return pixels.mean(axis=0).astype(np.float32)
    dark = cv2.erode(img.min(axis=2), np.ones((15, 15), np.uint8))
    n = max(1, dark.size // 1000)
    brightest = np.argpartition(dark.ravel(), dark.size - n)[-n:]
    return img.reshape(-1, 3)[brightest].mean(axis=0).astype(np.float32)

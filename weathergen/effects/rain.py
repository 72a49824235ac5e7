"""Rain streaks (Garg & Nayar 2004-2007; Halder et al. ICCV 2019), rendered from a drop population.

Drops follow the Marshall-Palmer size distribution N(D) = 8000 exp(-Lambda D) per m^3 per mm,
Lambda = 4.1 R^-0.21 per mm for a rain rate R in mm/h, and fall at the Atlas et al. (1973)
terminal speed v(D) = 9.65 - 10.3 exp(-0.6 D) m/s (D in mm). They are placed uniformly in the
camera frustum and projected with the intrinsics. During the exposure T a drop at depth z moves
f v T / z pixels (its streak) and its image is f D / z pixels wide; wind tilts the fall direction
by the sampled angle. Photometry follows Garg & Nayar: a drop refracts a wide field of view and so
is brighter than the background it covers, but it stays over one pixel for only a fraction of the
exposure. The time-integrated coverage of a streak equals the area of the drop's image,
pi/4 (f D / z)^2 px^2, spread along its path; the layer opacity is 1 - exp(-coverage).
Drops behind a scene surface are hidden (per streak sample, from the depth map), and each streak is
blurred by its width and by the thin-lens circle of confusion.

Only drops whose image is at least ``min_width_px`` wide are drawn as streaks: the many smaller and
farther ones are individually invisible and act together as the rain's extinction veil,
beta_rain = 0.312 R^0.67 per km (Weber 2015), applied like haze (see :func:`haze.rain_extinction`).

Rendering is vectorised: drops are sampled along their streaks, splatted bilinearly with one
``np.bincount`` per blur class and each class is blurred once with a separable Gaussian.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from weathergen.camera import Camera
from weathergen.effects.haze import estimate_airlight, haze, rain_extinction
from weathergen.effects.util import (
    exp_in_place,
    expand3,
    keeps_dtype,
    linear_to_srgb,
    mix,
    srgb_to_linear,
)

MP_N0 = 8000.0  # Marshall-Palmer intercept, per m^3 per mm
D_MAX_MM = 6.0  # drops larger than ~6 mm break up
_BLUR_EDGES = np.array([0.0, 0.7, 1.4, 2.8, 5.6, np.inf])


def mp_lambda(rate_mm_h: float) -> float:
    """Marshall-Palmer slope Lambda (1/mm) for rain rate R (mm/h): 4.1 R^-0.21.

    >>> round(mp_lambda(10.0), 3)  # 10 mm/h
    2.528
    """
    return 4.1 * float(rate_mm_h) ** -0.21


def terminal_speed(diameter_mm: np.ndarray) -> np.ndarray:
    """Atlas et al. (1973) terminal fall speed (m/s) of drops of diameter D (mm).

    >>> terminal_speed([1.0, 2.0, 5.0]).round(2)  # 1, 2, 5 mm drops, m/s
    array([4.  , 6.55, 9.14])
    """
    d = np.asarray(diameter_mm, dtype=np.float64)
    return np.maximum(9.65 - 10.3 * np.exp(-0.6 * d), 0.05)


def number_density(rate_mm_h: float, d_min_mm: float = 0.0, d_max_mm: float = D_MAX_MM) -> float:
    """Drops per m^3 with diameter in [d_min, d_max] mm under Marshall-Palmer at R mm/h.

    >>> round(number_density(10.0))  # all drops up to 6 mm at 10 mm/h, per m^3
    3165
    """
    lam = mp_lambda(rate_mm_h)
    return MP_N0 / lam * (np.exp(-lam * d_min_mm) - np.exp(-lam * d_max_mm))


@dataclass
class Drops:
    """A drop population in the camera frame: mid-exposure pixel (u, v), depth z (m), D (mm)."""

    u: np.ndarray
    v: np.ndarray
    z: np.ndarray
    d_mm: np.ndarray

    def __len__(self) -> int:
        return int(self.z.size)


def sample_drops(
    camera: Camera,
    rate_mm_h: float,
    rng: np.random.Generator,
    z_min_m: float = 0.2,
    z_max_m: float = 40.0,
    min_width_px: float = 0.35,
    margin: float = 0.1,
) -> Drops:
    """Draw the drops that image at least ``min_width_px`` wide in the camera frustum.

    Diameters are drawn in 0.1 mm bins; bin b is visible out to z = f D / min_width_px, and its
    expected count is N(D) dD times the frustum volume (1/3)(z2^3 - z1^3)(W/fx)(H/fy) enlarged by
    ``margin`` on each side so streaks entering the frame are drawn. Counts are Poisson; depth is
    drawn with density proportional to z^2 (uniform in volume), pixel position uniformly.
    """
    if rate_mm_h <= 0:
        empty = np.zeros(0)
        return Drops(empty, empty, empty, empty)
    lam = mp_lambda(rate_mm_h)
    f = np.sqrt(camera.fx * camera.fy)
    edges = np.arange(0.1, D_MAX_MM + 1e-9, 0.1)
    d_lo, d_hi = edges[:-1], edges[1:]
    d_mid = 0.5 * (d_lo + d_hi)
    per_m3 = MP_N0 / lam * (np.exp(-lam * d_lo) - np.exp(-lam * d_hi))
    z2 = np.minimum(z_max_m, f * d_mid * 1e-3 / min_width_px)
    z1 = np.minimum(z_min_m, z2)
    span_u, span_v = 1 + 2 * margin, 1 + 2 * margin
    solid = (camera.width / camera.fx) * (camera.height / camera.fy) * span_u * span_v
    z1_3, z2_3 = z1**3, z2**3  # per bin, gathered per drop below (the same powers)
    volume = (z2_3 - z1_3) / 3.0 * solid
    counts = rng.poisson(per_m3 * volume)
    n = int(counts.sum())
    bin_of = np.repeat(np.arange(d_mid.size), counts)
    d_mm = d_lo[bin_of] + rng.random(n) * 0.1
    a, b = z1_3[bin_of], z2_3[bin_of]
    z = np.cbrt(a + rng.random(n) * (b - a))
    u = (rng.random(n) * span_u - margin) * camera.width - 0.5
    v = (rng.random(n) * span_v - margin) * camera.height - 0.5
    return Drops(u=u, v=v, z=z, d_mm=d_mm)


def streak_image_angle_deg(camera: Camera, angle_deg: float) -> float:
    """Image-plane angle of streaks (degrees from the image's vertical, clockwise positive).

    ``angle_deg`` is the physical fall direction from vertical in the camera's x-y plane
    (wind pushes drops toward +x for positive angles); with fx != fy the image angle differs.

    >>> square = Camera(fx=500.0, fy=500.0, cx=127.5, cy=63.5, width=256, height=128)
    >>> streak_image_angle_deg(square, 20.0)  # square pixels: the image shows the fall angle
    20.0
    >>> kitti_stretched = Camera(fx=595.0, fy=985.0, cx=511.5, cy=255.5, width=1024, height=512)
    >>> round(streak_image_angle_deg(kitti_stretched, 20.0), 1)  # 1242x375 -> 1024x512
    12.4
    """
    t = np.tan(np.radians(angle_deg))
    return float(np.degrees(np.arctan2(camera.fx * t, camera.fy)))


@dataclass
class StreakSamples:
    """The visible streaks of one rain draw, sampled along their paths; what the lens does not
    change (the streaks' geometry depends on the intrinsics, the depth and the draw only).

    Per visible streak: depth ``z`` (m) and image width ``width`` (px); per sample inside the
    frame: its streak (``streak``), flat pixel index (``pixel``) and coverage (``mass``,
    px^2, float32), in splatting order; ``shape`` (H, W); ``stats`` as :func:`rain_layer`'s.
    """

    z: np.ndarray
    width: np.ndarray
    streak: np.ndarray
    pixel: np.ndarray
    mass: np.ndarray
    shape: tuple[int, int]
    stats: dict


def streak_samples(
    camera: Camera,
    distance_m: np.ndarray,
    rate_mm_h: float,
    angle_deg: float,
    rng: np.random.Generator,
    exposure_s: float | None = None,
    min_width_px: float = 0.35,
    z_min_m: float = 0.2,
    z_max_m: float = 40.0,
    max_samples_per_streak: int = 160,
) -> StreakSamples:
    """Draw the drops of one rain draw and sample their visible streaks (see
    :func:`rain_layer`, which splats them; arguments as there)."""
    h, w = camera.height, camera.width
    if distance_m.shape != (h, w):
        raise ValueError(f"distance map {distance_m.shape} does not match camera {h} x {w}")
    exposure = camera.exposure_s if exposure_s is None else exposure_s
    drops = sample_drops(camera, rate_mm_h, rng, z_min_m, z_max_m, min_width_px)
    stats = {"n_streaks": len(drops)}
    if len(drops) == 0:
        none, no_mass = np.zeros(0, np.int64), np.zeros(0, np.float32)
        return StreakSamples(drops.z, drops.z, none, none, no_mass, (h, w), stats)

    tan = np.tan(np.radians(angle_deg))
    speed = terminal_speed(drops.d_mm)
    du = camera.fx * speed * tan * exposure / drops.z
    dv = camera.fy * speed * exposure / drops.z
    width = np.sqrt(camera.fx * camera.fy) * drops.d_mm * 1e-3 / drops.z
    # Occlusion per drop at its mid-exposure pixel: hidden where the scene is nearer than the drop.
    ui = np.rint(drops.u).astype(np.int64)
    vi = np.rint(drops.v).astype(np.int64)
    reach = 0.5 * (np.abs(du) + np.abs(dv)) + width + 1
    on_frame = (ui + reach >= 0) & (ui - reach < w) & (vi + reach >= 0) & (vi - reach < h)
    uc, vc = np.clip(ui, 0, w - 1), np.clip(vi, 0, h - 1)
    ray = np.sqrt(1 + ((uc - camera.cx) / camera.fx) ** 2 + ((vc - camera.cy) / camera.fy) ** 2)
    keep = on_frame & (distance_m.reshape(-1)[vc * w + uc] > drops.z * ray)
    stats["n_visible_streaks"] = int(keep.sum())
    du, dv, width, z = du[keep], dv[keep], width[keep], drops.z[keep]
    u0, v0 = drops.u[keep], drops.v[keep]

    length = np.hypot(du, dv)
    n_s = np.clip(np.ceil(length).astype(np.int64) + 1, 1, max_samples_per_streak)
    mass = (np.pi / 4 * width * width / n_s).astype(np.float32)

    idx = np.repeat(np.arange(z.size), n_s)
    start = np.cumsum(n_s) - n_s
    step = (1.0 / np.maximum(n_s - 1, 1)).astype(np.float32)
    frac = (np.arange(idx.size) - start[idx]).astype(np.float32) * step[idx]
    frac -= np.where(n_s > 1, np.float32(0.5), np.float32(0.0))[idx]
    x = u0.astype(np.float32)[idx] + frac * du.astype(np.float32)[idx]
    y = v0.astype(np.float32)[idx] + frac * dv.astype(np.float32)[idx]
    xi = np.rint(x).astype(np.int64)
    yi = np.rint(y).astype(np.int64)
    inside = (xi >= 0) & (yi >= 0) & (xi < w) & (yi < h)
    stats["visible_samples"] = int(inside.sum())
    streak = idx[inside]
    pixel = yi[inside] * w + xi[inside]
    return StreakSamples(z, width, streak, pixel, mass[streak], (h, w), stats)


def splat_streaks(samples: StreakSamples, camera: Camera) -> np.ndarray:
    """The opacity (H x W float32 in [0, 1)) of ``samples`` seen through ``camera``'s lens: each
    streak blurred by its width and its circle of confusion, one blur per blur class."""
    h, w = samples.shape
    if samples.z.size == 0:
        return np.zeros((h, w), np.float32)
    coc = camera.circle_of_confusion_px(samples.z)
    width = samples.width
    sigma = np.sqrt(width * width / 12.0 + coc * coc / 16.0)
    blur_class = np.searchsorted(_BLUR_EDGES, sigma, side="right") - 1
    used = np.flatnonzero(np.bincount(blur_class, minlength=_BLUR_EDGES.size - 1))
    sample_class = blur_class[samples.streak]
    acc = np.empty((h, w), np.float32)
    coverage = np.zeros((h, w), np.float32)
    for c in used:
        # one class's float64 sums (a class's samples in splatting order: per pixel the sums
        # of one bincount over all classes), rounded to float32 into one reused plane
        sel = sample_class == c
        sums = np.bincount(samples.pixel[sel], samples.mass[sel], minlength=h * w)
        np.copyto(acc.reshape(-1), sums, casting="same_kind")
        coverage += _blur(
            acc, float(np.sqrt(max(_BLUR_EDGES[c], 0.35) * min(_BLUR_EDGES[c + 1], 11.2)))
        )
    np.negative(coverage, out=coverage)
    exp_in_place(coverage)
    return np.subtract(np.float32(1.0), coverage, out=coverage)


def rain_layer(
    camera: Camera,
    distance_m: np.ndarray,
    rate_mm_h: float,
    angle_deg: float,
    rng: np.random.Generator,
    exposure_s: float | None = None,
    min_width_px: float = 0.35,
    z_min_m: float = 0.2,
    z_max_m: float = 40.0,
    max_samples_per_streak: int = 160,
) -> tuple[np.ndarray, dict]:
    """Render the opacity of the rain streak layer (H x W float32 in [0, 1)).

    ``distance_m`` is the scene's ray distance (metres, +inf = sky) used for occlusion;
    ``angle_deg`` the fall direction from vertical; ``exposure_s`` defaults to the camera's.
    Returns the opacity and statistics (number of drops drawn, visible samples). The drops and
    their streaks (:func:`streak_samples`) do not depend on the lens, their blur does
    (:func:`splat_streaks`).
    """
    samples = streak_samples(
        camera,
        distance_m,
        rate_mm_h,
        angle_deg,
        rng,
        exposure_s,
        min_width_px,
        z_min_m,
        z_max_m,
        max_samples_per_streak,
    )
    return splat_streaks(samples, camera), samples.stats


def _blur(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur; wide ones at half resolution (mass-preserving up to the resampling)."""
    if sigma < 2.5:
        return cv2.GaussianBlur(x, (0, 0), sigma)
    h, w = x.shape
    small: np.ndarray = cv2.resize(x, (w // 2, h // 2), interpolation=cv2.INTER_AREA) * 4.0
    small = cv2.GaussianBlur(small, (0, 0), sigma / 2)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR) * 0.25


def drop_radiance(
    linear: np.ndarray, sky_linear: tuple[float, float, float] | np.ndarray
) -> np.ndarray:
    """Radiance of a drop at every pixel, in linear light (float32 H x W x 3).

    A drop refracts a ~165 degree field of view, so its radiance is ~0.94 of the mean radiance of
    that wide environment (Garg & Nayar 2007): for a forward-looking camera about half of it is
    the sky above (``sky_linear``, linear RGB) and half the local scene seen at very low
    resolution (``linear``, the linear-light image). It never falls below the radiance of the
    background it covers, so drops are brighter than what they cover.
    """
    h, w = linear.shape[:2]
    small = cv2.resize(linear, (max(1, w // 32), max(1, h // 32)), interpolation=cv2.INTER_AREA)
    env = small * np.float32(0.47) + np.asarray(sky_linear, np.float32) * np.float32(0.47)
    env = cv2.resize(env, (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.max(env, linear, dst=env)


def composite_streaks(
    image: np.ndarray, alpha3: np.ndarray, sky: tuple[float, float, float] | np.ndarray
) -> np.ndarray:
    """Blend the streak layer into ``image`` (float32 sRGB in [0, 1]) in linear light.

    Garg & Nayar's brightness law is one of irradiance, dI = (tau / T)(E_drop - E_bg), so the
    blend I' = I + alpha (E_drop - I) runs on linear values (the image's sRGB encoding undone and
    redone); ``alpha3`` is the layer opacity (H x W x 3), ``sky`` the sky's sRGB radiance (the
    atmospheric light). Done on 8-bit values instead, a streak over a dark road would lose about
    half its contrast.
    """
    linear = srgb_to_linear(image)
    sky_linear = srgb_to_linear(np.asarray(sky, np.float32).reshape(1, 1, -1)).reshape(-1)
    radiance = drop_radiance(linear, sky_linear)
    blend = mix(linear, radiance, alpha3, out=radiance)
    return linear_to_srgb(blend, out=blend)


@keeps_dtype
def rain_streaks(
    image: np.ndarray,
    distance_m: np.ndarray,
    camera: Camera,
    rate_mm_h: float,
    angle_deg: float,
    rng: np.random.Generator,
    airlight: float | tuple[float, float, float] | np.ndarray | None = None,
    exposure_s: float | None = None,
    min_width_px: float = 0.35,
) -> np.ndarray:
    """Rain at ``rate_mm_h`` (mm/h) falling at ``angle_deg`` from vertical, over ``image``.

    ``image`` H x W x 3 RGB (uint8, or float in [0, 1]); ``distance_m`` the ray distance map in
    metres (+inf = sky). ``airlight`` is the sky's radiance (fraction of full scale); without it
    it is estimated from the image (:func:`weathergen.effects.haze.estimate_airlight`). The
    rain's extinction veil toward that light is applied first, then the streaks are blended in
    linear light (:func:`composite_streaks`). Sky pixels keep their own radiance under the veil
    (along a sky ray the airlight is what the ray shows, as ``synth`` composes it), so a real
    sky keeps its clouds; the streaks in front of it are blended in as anywhere else.

    >>> cam = Camera(fx=500.0, fy=500.0, cx=127.5, cy=63.5, width=256, height=128)
    >>> clean = np.full((128, 256, 3), 60, np.uint8)  # a dark road 20 m away ...
    >>> clean[:40] = 200  # ... under a bright sky
    >>> distance = np.full((128, 256), 20.0)
    >>> distance[:40] = np.inf
    >>> rainy = rain_streaks(clean, distance, cam, 25.0, 10.0, np.random.default_rng(0))
    >>> bool((rainy[40:] > 60).all()), bool((rainy[:40] == 200).all())  # road veiled, sky kept
    (True, True)
    >>> again = rain_streaks(clean, distance, cam, 25.0, 10.0, np.random.default_rng(0))
    >>> bool((again == rainy).all())  # the generator decides every streak
    True
    """
    sky = estimate_airlight(image, distance_m) if airlight is None else airlight
    sky3 = np.broadcast_to(np.asarray(sky, np.float32), (3,))
    veiled = haze(image, distance_m, rain_extinction(rate_mm_h), sky3)
    np.copyto(veiled, image, where=np.isposinf(distance_m)[..., None])
    image = veiled
    alpha, _ = rain_layer(
        camera, distance_m, rate_mm_h, angle_deg, rng, exposure_s, min_width_px=min_width_px
    )
    return composite_streaks(image, expand3(alpha), sky3)

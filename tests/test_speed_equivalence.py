"""The speed-ups of issue 30 compute the same bits as the code they replaced.

Each test keeps the replaced computation (as it was in weathergen before issue 30) and checks
that the new one gives exactly the same array, bit for bit, on small random inputs of several
shapes (odd widths and heights included, so no vector-width or strip boundary hides a
difference). Equality, not closeness: synthesis promises the same bytes for the same seed.
The exceptions are round two's stated model changes: the linear-light power through OpenCV's
log and exp instead of cv2.pow, held within cv2.pow's own error and 1 DN in 8 bits, and
float32 exp through OpenCV instead of np.exp, held within np.exp's error (the references of
the functions that use it compute their exp that way, so the rest is still asserted equal).
"""

from __future__ import annotations

import numpy as np
import pytest

from weathergen.depth.rowfilter import ITERATIONS, smooth_rows

SHAPES = [(1, 2), (3, 17), (8, 64), (13, 101), (40, 257)]


def _smooth_rows_before(values, weight, guide, sigma_s, sigma_r):
    """weathergen.depth.rowfilter.smooth_rows before issue 30 (stepping the H x W x 2 signal
    column by column in place)."""
    g = np.asarray(guide)
    g = g.astype(np.float64) / 255.0 if g.dtype == np.uint8 else g.astype(np.float64)
    if g.ndim == 2:
        g = g[..., None]
    steps = 1.0 + (sigma_s / sigma_r) * np.abs(np.diff(g, axis=1)).sum(axis=2)
    w = np.asarray(weight, dtype=np.float64)
    signal = np.stack([np.asarray(values, dtype=np.float64) * w, w], axis=-1)
    n_cols = signal.shape[1]
    for i in range(ITERATIONS):
        sigma_i = (
            sigma_s * np.sqrt(3.0) * 2.0 ** (ITERATIONS - i - 1) / np.sqrt(4.0**ITERATIONS - 1)
        )
        decay = np.exp(-np.sqrt(2.0) / sigma_i) ** steps
        for x in range(1, n_cols):
            signal[:, x] += decay[:, x - 1, None] * (signal[:, x - 1] - signal[:, x])
        for x in range(n_cols - 2, -1, -1):
            signal[:, x] += decay[:, x, None] * (signal[:, x + 1] - signal[:, x])
    num, den = signal[..., 0], signal[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = num / den
    return np.where(den > 1e-6, out, values)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("guide_dtype", [np.uint8, np.float32])
def test_row_filter_is_bit_identical_to_the_column_stepping_loop(shape, guide_dtype):
    rng = np.random.default_rng(sum(shape))
    h, w = shape
    values = rng.random((h, w)) * 0.2
    weight = (rng.random((h, w)) > 0.6) * rng.random((h, w))
    guide = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    if guide_dtype is np.float32:
        guide = guide.astype(np.float32) / 255.0
    for sigma_s, sigma_r in ((7.5, 0.3), (60.0, 0.1)):
        new = smooth_rows(values, weight, guide, sigma_s, sigma_r)
        old = _smooth_rows_before(values, weight, guide, sigma_s, sigma_r)
        assert new.dtype == old.dtype and new.shape == old.shape
        assert np.array_equal(new, old, equal_nan=True)


def _boundary_dp_before(cost, horizon_v, camera_height_m, band_m, smooth, jump):
    """weathergen.depth.freespace.boundary_dp before issue 30 (a new step array per column)."""
    from weathergen.depth.freespace import px_per_metre_up

    h, w = cost.shape
    v0 = max(0, int(np.floor(horizon_v)) + 1)
    if v0 >= h:
        return np.full(w, h - 1, np.int64)
    rows = np.arange(v0, h)
    n = len(rows)
    c = np.vstack([np.zeros((1, w)), np.cumsum(cost[v0:], axis=0, dtype=np.float64)])
    i = np.arange(n)
    below = c[n] - c[i + 1]
    band = np.maximum(1, np.rint(band_m * px_per_metre_up(rows, horizon_v, camera_height_m)))
    lo = np.maximum(0, i - band.astype(int) + 1)
    above = (i + 1 - lo)[:, None] - (c[i + 1] - c[lo])
    unary = np.vstack([c[n][None, :], below + above])
    states = np.arange(n + 1)
    pair = np.minimum(smooth * np.abs(states[:, None] - states[None, :]), jump)
    total = unary[:, 0].copy()
    back = np.zeros((w, n + 1), np.int64)
    for col in range(1, w):
        step = total[None, :] + pair
        back[col] = np.argmin(step, axis=1)
        total = step[states, back[col]] + unary[:, col]
    state = np.empty(w, np.int64)
    state[-1] = int(np.argmin(total))
    for col in range(w - 1, 0, -1):
        state[col - 1] = back[col, state[col]]
    return np.where(state == 0, v0, rows[np.maximum(state - 1, 0)]).astype(np.int64)


@pytest.mark.parametrize("shape", [(5, 3), (30, 41), (64, 128), (97, 203)])
def test_free_space_dp_is_bit_identical_to_a_new_array_per_column(shape):
    from weathergen.depth.freespace import boundary_dp

    rng = np.random.default_rng(shape[1])
    h, w = shape
    # blocks on the road and noise: ties and near-ties between states are common
    cost = (rng.random((h, w)) < 0.1).astype(np.float32) * rng.random((h, w), np.float32)
    cost[h // 2 :, w // 3 : w // 2] = 1.0
    for horizon in (h * 0.3, h * 0.3 + 0.5, -3.0, h + 1.0):
        for smooth, jump in ((0.05, 2.0), (0.5, 0.5)):
            new = boundary_dp(cost, horizon, 1.5, smooth=smooth, jump=jump)
            old = _boundary_dp_before(cost, horizon, 1.5, 0.5, smooth, jump)
            assert np.array_equal(new, old)


needs_glibc_defaults = pytest.mark.skipif(
    __import__("platform").libc_ver()[0] != "glibc"
    or any(
        __import__("os").environ.get(k)
        for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")
    ),
    reason="glibc's malloc with its default settings only",
)


@needs_glibc_defaults
def test_freed_frame_sized_arrays_are_reused_without_page_faults():
    """After keep_freed_memory a 1024 x 512 RGB float32 temporary (6 MB), allocated, written
    and freed over and over as rendering does, faults in no new pages: with glibc's defaults
    each one faulted in ~1,500 pages (mmap, or heap trimmed back at every free)."""
    import resource

    from weathergen.effects.util import keep_freed_memory

    assert keep_freed_memory()
    keep = np.ones((512, 1024, 3), np.float32)  # something live below, as in a renderer
    for _ in range(3):  # the heap grows to its working size once
        np.ones((512, 1024, 3), np.float32) * keep
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        a = np.ones((512, 1024, 3), np.float32)
        b = a * keep  # two frame-sized temporaries alive at once, then both freed
        del a, b
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    assert faults < 20 * 1536 // 10, f"{faults} page faults for 40 frame-sized temporaries"


def _sky_mask_before(
    image,
    measured=None,
    max_gradient=0.025,
    min_brightness=0.75,
    min_blue_brightness=0.35,
    min_area=0.002,
    colour_tolerance=0.12,
):
    """weathergen.depth.sky.sky_mask before issue 30 (every component's colour computed)."""
    import cv2

    rgb = image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else image.astype(np.float32)
    h, w = rgb.shape[:2]
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    gray = cv2.GaussianBlur(gray, (0, 0), 1.0)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    smooth = cv2.magnitude(gx, gy) < max_gradient
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    value = np.maximum(np.maximum(r, g), b)
    blue = (b > r) & (b >= g) & (value >= min_blue_brightness)
    candidate = smooth & ((value >= min_brightness) | blue)
    if measured is not None:
        has = np.asarray(measured) > 0
        near_point = cv2.dilate(has.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
        top = np.where(has.any(axis=0), has.argmax(axis=0), h)
        candidate &= ~near_point & (np.arange(h)[:, None] < top[None, :])
    n, labels, stats, _ = cv2.connectedComponentsWithStats(candidate.view(np.uint8), connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA]
    open_top = np.zeros(n, bool)
    open_top[np.unique(labels[0][candidate[0]])] = True
    open_top[0] = False
    open_top &= area >= min_area * h * w
    if not open_top.any():
        return np.zeros((h, w), bool)
    inside = labels > 0
    lab = labels[inside]
    pixels = rgb[inside]
    count = np.maximum(np.bincount(lab, minlength=n), 1)
    colour = np.stack([np.bincount(lab, pixels[:, c], minlength=n) / count for c in range(3)], 1)
    sky_colour = np.median(rgb[open_top[labels]][::7], axis=0)
    close = np.abs(colour - sky_colour).max(axis=1) <= colour_tolerance
    bottom = stats[:, cv2.CC_STAT_TOP] + stats[:, cv2.CC_STAT_HEIGHT]
    detached_ok = (area >= 0.25 * min_area * h * w) & (bottom <= h // 2)
    keep = close & (open_top | detached_ok)
    keep[0] = False
    return keep[labels]


def _sky_test_images():
    """Demo frames with a bright patch open to the top and a detached blue one, a few shared
    KITTI frames where present (real skies, trees, wires), each with and without a measured
    depth map."""
    from weathergen.datasets.demo import DemoDataset

    out = []
    for size in ((256, 128), (97, 61)):
        for i in range(3):
            f = DemoDataset("test", size, n_frames=3).load(i)
            img = f.image.copy()
            img[: size[1] // 6, size[0] // 3 : size[0] // 2] = (240, 240, 245)
            img[size[1] // 4 : size[1] // 3, 4:20] = (90, 120, 200)
            out.append((img, np.where(np.isfinite(f.depth), f.depth, 0.0).astype(np.float32)))
    from tests.conftest import shared_data
    from weathergen.imageio import read_rgb

    drive = shared_data() / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_unknownA_sync"
    for i in (0, 7, 14):
        path = drive / "image_02" / "data" / f"{i:010d}.png"
        if path.is_file():
            out.append((read_rgb(path), None))
    return out


def test_sky_mask_is_bit_identical_to_every_components_colour():
    """The colours of the components that can be sky only (open to the top, or detached in the
    upper half): the same mask as computing every component's."""
    from weathergen.depth.sky import sky_mask

    for img, measured in _sky_test_images():
        for m in (measured, None):
            new, old = sky_mask(img, m), _sky_mask_before(img, m)
            assert new.dtype == old.dtype and np.array_equal(new, old)


@pytest.mark.parametrize("threshold", [-0.1, 0.0, 0.35, 0.75, 0.7499, 1.0, 1.01])
def test_sky_thresholds_on_codes_match_the_float_values(threshold):
    from weathergen.depth.sky import _least_code

    codes = np.arange(256, dtype=np.uint8)
    values = codes.astype(np.float32) / 255.0
    assert np.array_equal(codes.astype(int) >= _least_code(threshold), values >= threshold)


def test_sky_mask_with_other_thresholds_is_bit_identical():
    from weathergen.depth.sky import sky_mask

    img, measured = _sky_test_images()[0]
    for bright, blue in ((0.5, 0.2), (1.0, 1.0), (0.0, 0.9), (1.01, 1.01)):
        new = sky_mask(img, measured, min_brightness=bright, min_blue_brightness=blue)
        old = _sky_mask_before(img, measured, min_brightness=bright, min_blue_brightness=blue)
        assert np.array_equal(new, old)
        fimg = img.astype(np.float32) / 255.0  # the float path is the old one
        assert np.array_equal(
            sky_mask(fimg, measured, min_brightness=bright),
            _sky_mask_before(fimg, measured, min_brightness=bright),
        )


def test_to_uint8_is_bit_identical_to_a_copy_then_maximum():
    import cv2

    from weathergen.effects.util import to_uint8

    rng = np.random.default_rng(5)
    for shape in ((1, 1, 3), (7, 13, 3), (512, 1024, 3)):
        img = (rng.random(shape, dtype=np.float32) * 1.4 - 0.2).astype(np.float32)
        odd = np.float32([-0.0, 0.5 / 255, 1.5 / 255, np.nan])  # ties and odd values
        img.reshape(-1)[: min(4, img.size)] = odd[: min(4, img.size)]
        old = cv2.convertScaleAbs(np.maximum(img, 0.0, out=img.copy()), alpha=255.0)
        assert np.array_equal(to_uint8(img), old)
        assert np.array_equal(to_uint8(img.astype(np.float64)), old)


def _srgb_to_linear_before(image):
    """weathergen.effects.util.srgb_to_linear before issue 30 (np.maximum into a new array)."""
    import cv2

    x = np.maximum(np.asarray(image, dtype=np.float32), np.float32(0.0))
    x += np.float32(0.055)
    x *= np.float32(1 / 1.055)
    return cv2.pow(x, 2.4)


def _linear_to_srgb_before(image):
    """weathergen.effects.util.linear_to_srgb before issue 30."""
    import cv2

    y = np.maximum(np.asarray(image, dtype=np.float32), np.float32((0.055 / 1.055) ** 2.4))
    y = cv2.pow(y, 1 / 2.4)
    y *= np.float32(1.055)
    y -= np.float32(0.055)
    return y


def _composite_streaks_before(image, alpha3, sky):
    """weathergen.effects.rain.composite_streaks (with drop_radiance and util.mix) before
    issue 30: a new array for every step."""
    import cv2

    linear = _srgb_to_linear_before(image)
    sky_linear = _srgb_to_linear_before(np.asarray(sky, np.float32).reshape(1, 1, -1)).reshape(-1)
    h, w = linear.shape[:2]
    small = cv2.resize(linear, (max(1, w // 32), max(1, h // 32)), interpolation=cv2.INTER_AREA)
    env = small * np.float32(0.47) + np.asarray(sky_linear, np.float32) * np.float32(0.47)
    env = cv2.resize(env, (w, h), interpolation=cv2.INTER_LINEAR)
    radiance = np.maximum(env, linear)
    mixed = cv2.add(linear, cv2.multiply(cv2.subtract(radiance, linear), alpha3))
    return _linear_to_srgb_before(mixed)


def _rgb_test_images(rng):
    """Float RGB images of several shapes, values a little outside [0, 1] included."""
    for h, w in [(1, 1), (3, 17), (8, 64), (13, 101), (40, 257), (512, 1024)]:
        img = rng.random((h, w, 3), dtype=np.float32) * np.float32(1.2) - np.float32(0.1)
        img.reshape(-1)[:2] = (-0.0, 0.0)[: img.size]
        yield img


POWER_RTOL, POWER_ATOL = 2e-6, 1e-6  # exp(p ln x) through OpenCV against cv2.pow


def _within_one_dn(new, old) -> bool:
    """At most 1 DN apart once both are rounded to 8 bits, as synthesis stores them."""
    from weathergen.effects.util import to_uint8

    return int(np.abs(to_uint8(new).astype(np.int16) - to_uint8(old)).max(initial=0)) <= 1


def test_srgb_conversions_are_within_cv2_pows_error():
    """The linear-light power as exp(p ln x) through OpenCV's log and exp (round two's one
    model change): within cv2.pow's own error (~1e-6 relative) of the cv2.pow form (values a
    little outside [0, 1] included), at most 1 DN in 8 bits, and every 8-bit code's round trip
    back to itself."""
    from weathergen.effects.util import linear_to_srgb, srgb_to_linear, to_uint8

    rng = np.random.default_rng(30)
    for img in _rgb_test_images(rng):
        for new, old in (
            (srgb_to_linear(img), _srgb_to_linear_before(img)),
            (linear_to_srgb(img), _linear_to_srgb_before(img)),
        ):
            np.testing.assert_allclose(new, old, rtol=POWER_RTOL, atol=POWER_ATOL)
            assert _within_one_dn(new, old)
        out = img.copy()
        assert linear_to_srgb(out, out=out) is out
        np.testing.assert_allclose(
            out, _linear_to_srgb_before(img), rtol=POWER_RTOL, atol=POWER_ATOL
        )
    one_d = np.float32([0.5, 1.0, -0.25])
    assert srgb_to_linear(one_d).shape == one_d.shape
    codes = np.arange(256, dtype=np.uint8)[None, :, None].repeat(3, axis=2)
    back = to_uint8(linear_to_srgb(srgb_to_linear(codes.astype(np.float32) / 255.0)))
    assert np.array_equal(back, codes)


def test_streak_composite_is_within_one_dn_of_a_new_array_per_step():
    """The composite (its power through OpenCV's log and exp): within cv2.pow's error of the
    old composite, at most 1 DN in 8 bits; the input left alone."""
    from weathergen.effects.rain import composite_streaks

    rng = np.random.default_rng(31)
    for img in _rgb_test_images(rng):
        alpha = rng.random(img.shape[:2], dtype=np.float32)
        alpha[rng.random(alpha.shape) < 0.5] = 0.0  # streak-free pixels are common
        alpha3 = np.repeat(alpha[..., None], 3, axis=2)
        for sky in ((0.85, 0.85, 0.85), np.float32([0.6, 0.7, 0.95])):
            before = img.copy()
            new = composite_streaks(img, alpha3, sky)
            assert np.array_equal(img, before)  # the input is left alone
            old = _composite_streaks_before(img, alpha3, sky)
            np.testing.assert_allclose(new, old, rtol=POWER_RTOL, atol=POWER_ATOL)
            assert _within_one_dn(new, old)


def _rain_layer_before(
    camera, distance_m, rate_mm_h, angle_deg, rng, exposure_s=None, max_samples_per_streak=160
):
    """weathergen.effects.rain.rain_layer before issue 30 (one function: the drops drawn and
    their streaks sampled again for every lens), its exp as round two computes it
    (util.exp_in_place, a model change tested on its own)."""
    from weathergen.effects.rain import _BLUR_EDGES, _blur, sample_drops, terminal_speed
    from weathergen.effects.util import exp_in_place

    h, w = camera.height, camera.width
    exposure = camera.exposure_s if exposure_s is None else exposure_s
    drops = sample_drops(camera, rate_mm_h, rng, 0.2, 40.0, 0.35)
    stats = {"n_streaks": len(drops)}
    if len(drops) == 0:
        return np.zeros((h, w), np.float32), stats
    tan = np.tan(np.radians(angle_deg))
    speed = terminal_speed(drops.d_mm)
    du = camera.fx * speed * tan * exposure / drops.z
    dv = camera.fy * speed * exposure / drops.z
    width = np.sqrt(camera.fx * camera.fy) * drops.d_mm * 1e-3 / drops.z
    ui = np.rint(drops.u).astype(np.int64)
    vi = np.rint(drops.v).astype(np.int64)
    reach = 0.5 * (np.abs(du) + np.abs(dv)) + width + 1
    on_frame = (ui + reach >= 0) & (ui - reach < w) & (vi + reach >= 0) & (vi - reach < h)
    uc, vc = np.clip(ui, 0, w - 1), np.clip(vi, 0, h - 1)
    ray = np.sqrt(1 + ((uc - camera.cx) / camera.fx) ** 2 + ((vc - camera.cy) / camera.fy) ** 2)
    keep = on_frame & (distance_m[vc, uc] > drops.z * ray)
    stats["n_visible_streaks"] = int(keep.sum())
    du, dv, width, z = du[keep], dv[keep], width[keep], drops.z[keep]
    u0, v0 = drops.u[keep], drops.v[keep]
    length = np.hypot(du, dv)
    n_s = np.clip(np.ceil(length).astype(np.int64) + 1, 1, max_samples_per_streak)
    coc = camera.circle_of_confusion_px(z)
    sigma = np.sqrt(width * width / 12.0 + coc * coc / 16.0)
    blur_class = np.searchsorted(_BLUR_EDGES, sigma, side="right") - 1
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
    used = np.flatnonzero(np.bincount(blur_class, minlength=_BLUR_EDGES.size - 1))
    compact = np.zeros(_BLUR_EDGES.size - 1, np.int64)
    compact[used] = np.arange(used.size)
    flat = (compact[blur_class] * (h * w))[idx][inside] + yi[inside] * w + xi[inside]
    acc = np.bincount(flat, mass[idx][inside], minlength=used.size * h * w)
    acc = acc.reshape(used.size, h, w).astype(np.float32)
    coverage = np.zeros((h, w), np.float32)
    for k, c in enumerate(used):
        coverage += _blur(
            acc[k], float(np.sqrt(max(_BLUR_EDGES[c], 0.35) * min(_BLUR_EDGES[c + 1], 11.2)))
        )
    return (1.0 - exp_in_place(-coverage)).astype(np.float32), stats


def _rain_cases():
    """Cameras of several sizes (odd ones included) and lenses, with open sky and a near wall."""
    from weathergen.camera import Camera

    for w, h in ((1024, 512), (257, 131), (97, 61)):
        cam = Camera(fx=0.58 * w, fy=1.9 * h, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
        dist = np.full((h, w), 25.0, np.float32)
        dist[: h // 3] = np.inf
        dist[h // 2 :, : w // 4] = 1.5  # a wall close by hides most drops behind it
        for lens in ((1.6, 1.2), (2.8, 2.3), (6.0, 6.0)):
            yield cam, cam.with_optics(*lens), dist


@pytest.mark.parametrize("rate", [0.0, 0.5, 8.0, 80.0])
def test_rain_layer_is_bit_identical_to_one_function_per_lens(rate):
    """The drops and streaks drawn once (streak_samples) and splatted through each lens
    (splat_streaks): the layer rain_layer drew and splatted in one go for every lens."""
    from weathergen.effects.rain import rain_layer, splat_streaks, streak_samples

    for k, (frame_cam, lens_cam, dist) in enumerate(_rain_cases()):
        angle, exposure = (-25.0, 10.0, 3.0)[k % 3], (0.002, 0.008, None)[k % 3]
        old, old_stats = _rain_layer_before(
            lens_cam, dist, rate, angle, np.random.default_rng(k), exposure
        )
        new, new_stats = rain_layer(lens_cam, dist, rate, angle, np.random.default_rng(k), exposure)
        assert new.dtype == old.dtype and np.array_equal(new, old) and new_stats == old_stats
        shared = streak_samples(frame_cam, dist, rate, angle, np.random.default_rng(k), exposure)
        assert np.array_equal(splat_streaks(shared, lens_cam), old)
        assert shared.stats == old_stats


def _apply_drops_before(image, layer):
    """weathergen.effects.drops.apply_drops before issue 30: the layer's content and its mask
    defocused over the whole frame (keep3 = 1 - defocused mask, H x W x 3, as trace_drops and
    refocus made it)."""
    import cv2

    from weathergen.effects.drops import _defocus
    from weathergen.effects.util import expand3

    keep3 = expand3(1.0 - _defocus(layer.mask, layer.blur_sigma_px))
    if layer.covered.size == 0:
        return image
    h, w = layer.mask.shape
    n = layer.covered.size
    rows = -(-n // 1024)
    mx = np.zeros(rows * 1024, np.float32)
    my = np.zeros(rows * 1024, np.float32)
    mx[:n] = layer.map_x.reshape(-1)[layer.covered]
    my[:n] = layer.map_y.reshape(-1)[layer.covered]
    seen = cv2.remap(
        image,
        mx.reshape(rows, 1024),
        my.reshape(rows, 1024),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    ).reshape(-1, 3)[:n]
    content = np.zeros((h * w, 3), np.float32)
    content[layer.covered] = seen * layer.shade.reshape(-1, 1)[layer.covered]
    c_b = _defocus(content.reshape(h, w, 3), layer.blur_sigma_px)
    return cv2.add(cv2.multiply(image, keep3), c_b)


def _drop_layers():
    """Traced drop layers on frames of even and odd sides, from a single drop to a glass
    crowded enough that the defocused drops cover the frame."""
    from weathergen.camera import Camera
    from weathergen.effects.drops import sample_geometry, trace_drops

    for (w, h), n_drops in (
        ((1024, 512), 60),
        ((257, 131), 1),
        ((97, 61), 25),
        ((96, 64), 400),
        ((64, 48), 0),
        ((320, 240), 3),
    ):
        cam = Camera(fx=0.58 * w, fy=1.9 * h, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
        geom = sample_geometry(cam, np.random.default_rng(w + n_drops), n_drops, 0.25)
        yield trace_drops(cam, geom, 0.25, 6.0)


@pytest.mark.parametrize("sigma", [0.1, 0.8, 1.63, 2.99, 3.0, 4.7, 9.0])
def test_drops_applied_per_region_are_bit_identical_to_the_whole_frame(sigma):
    """The defocus run over the layer's regions only (both blur paths, full and half
    resolution, odd frame sides included): the image the whole-frame defocus gave."""
    from dataclasses import replace

    from weathergen.effects.drops import apply_drops

    for k, layer in enumerate(_drop_layers()):
        lens = replace(layer, blur_sigma_px=sigma)  # as refocus sees it through another lens
        h, w = layer.mask.shape
        image = np.random.default_rng(k).random((h, w, 3), dtype=np.float32)
        before = image.copy()
        new = apply_drops(image, lens)
        assert np.array_equal(image, before)  # the input is left alone
        assert new.dtype == np.float32 and np.array_equal(new, _apply_drops_before(image, lens))


def _splat_streaks_before(samples, camera):
    """weathergen.effects.rain.splat_streaks before issue 30's round two: one bincount over
    every blur class into a (classes x H x W) float64 array, then one float32 copy of it (its
    exp as round two computes it, util.exp_in_place, a model change tested on its own)."""
    from weathergen.effects.rain import _BLUR_EDGES, _blur
    from weathergen.effects.util import exp_in_place

    h, w = samples.shape
    if samples.z.size == 0:
        return np.zeros((h, w), np.float32)
    coc = camera.circle_of_confusion_px(samples.z)
    sigma = np.sqrt(samples.width * samples.width / 12.0 + coc * coc / 16.0)
    blur_class = np.searchsorted(_BLUR_EDGES, sigma, side="right") - 1
    used = np.flatnonzero(np.bincount(blur_class, minlength=_BLUR_EDGES.size - 1))
    compact = np.zeros(_BLUR_EDGES.size - 1, np.int64)
    compact[used] = np.arange(used.size)
    flat = (compact[blur_class] * (h * w))[samples.streak] + samples.pixel
    acc = np.bincount(flat, samples.mass, minlength=used.size * h * w)
    acc = acc.reshape(used.size, h, w).astype(np.float32)
    coverage = np.zeros((h, w), np.float32)
    for k, c in enumerate(used):
        coverage += _blur(
            acc[k], float(np.sqrt(max(_BLUR_EDGES[c], 0.35) * min(_BLUR_EDGES[c + 1], 11.2)))
        )
    np.negative(coverage, out=coverage)
    exp_in_place(coverage)
    return np.subtract(np.float32(1.0), coverage, out=coverage)


@pytest.mark.parametrize("rate", [0.5, 8.0, 80.0])
def test_streaks_splatted_class_by_class_are_bit_identical_to_one_bincount(rate):
    """One float64 bincount per blur class, rounded into one reused float32 plane: the layer
    one bincount over all classes gave (every class's blur path, odd frame sides)."""
    from weathergen.effects.rain import splat_streaks, streak_samples

    for k, (frame_cam, lens_cam, dist) in enumerate(_rain_cases()):
        samples = streak_samples(frame_cam, dist, rate, 10.0, np.random.default_rng(k), 0.008)
        new = splat_streaks(samples, lens_cam)
        assert new.dtype == np.float32
        assert np.array_equal(new, _splat_streaks_before(samples, lens_cam))


@pytest.mark.parametrize("sigma", [0.1, 1.63, 3.0, 9.0])
def test_drops_applied_in_place_are_bit_identical_to_a_new_image(sigma):
    """apply_drops(in_place=True) writes the boxes into the image it is given (no copy of the
    frame): the image the whole-frame defocus gave, in the same array."""
    from dataclasses import replace

    from weathergen.effects.drops import apply_drops

    for k, layer in enumerate(_drop_layers()):
        lens = replace(layer, blur_sigma_px=sigma)
        h, w = layer.mask.shape
        image = np.random.default_rng(k).random((h, w, 3), dtype=np.float32)
        expected = _apply_drops_before(image.copy(), lens)
        new = apply_drops(image, lens, in_place=True)
        assert np.array_equal(new, expected)
        assert new is image or layer.covered.size == 0


def _toward_before(image, target, keep3):
    """weathergen.effects.util.toward before issue 30's round two (a new array per step)."""
    import cv2

    return cv2.add(cv2.multiply(cv2.subtract(image, target), keep3), target)


def test_toward_and_to_uint8_in_place_are_bit_identical():
    """toward computing into one array, and to_uint8 clamping in the image it is given: the
    values of a new array per step."""
    from weathergen.effects.util import cv_scalar, expand3, to_uint8, toward

    rng = np.random.default_rng(32)
    for img in _rgb_test_images(rng):
        keep3 = expand3(rng.random(img.shape[:2], dtype=np.float32))
        for target in (cv_scalar(0.85), cv_scalar(np.float32([0.6, 0.7, 0.95]))):
            assert np.array_equal(toward(img, target, keep3), _toward_before(img, target, keep3))
        img.reshape(-1)[-1:] = np.nan
        expected = to_uint8(img)
        assert np.array_equal(to_uint8(img, in_place=True), expected)
        assert not (img < 0).any()  # clamped where it lies


def test_renderer_overwrites_only_a_variants_own_buffer():
    """A variant with drops only (no haze, no rain: its veiled image is the frame's own) is
    rendered from a copy, and every variant renders the same bytes again: the in-place drop
    and 8-bit steps never write into what the variants share."""
    from weathergen.camera import Camera
    from weathergen.effects.compose import FrameRenderer
    from weathergen.effects.params import DropParams, HazeParams, RainParams, VariantParams

    w, h = 256, 128
    cam = Camera(fx=0.58 * w, fy=1.9 * h, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
    clean = np.random.default_rng(3).integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), 20.0, np.float32)
    depth[:30] = np.inf
    drops = DropParams(40, 0.25, 6.0, 0.0, (1.5, 4.0), (30.0, 45.0), 7)
    variants = [
        VariantParams(0, 1, 0, 0, None, None, drops),
        VariantParams(1, 1, 0, 0, HazeParams(0.02, (0.8, 0.8, 0.8)), None, drops),
        VariantParams(2, 1, 0, 0, None, RainParams("light", 8.0, 5.0, 0.004, 9), drops),
    ]
    renderer = FrameRenderer(clean, depth, cam)
    image = renderer.image.copy()
    first = [renderer.render(vp)[0] for vp in variants]
    assert np.array_equal(renderer.image, image)
    again = [renderer.render(vp)[0] for vp in variants[::-1]][::-1]
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(first[0], clean)  # the drops are there


def _transmission_before(distance_m, beta):
    """weathergen.effects.haze.transmission before issue 30's round two (the product, then
    exp into a new array)."""
    d = np.asarray(distance_m)
    dtype = np.float64 if d.dtype == np.float64 else np.float32
    return np.exp(dtype(-beta) * d.astype(dtype, copy=False))


def _estimate_airlight_sky_share_before(distance_m):
    """The sky share estimate_airlight compared with 0.005 before issue 30's round two."""
    return np.isposinf(np.asarray(distance_m)).mean()


EXP_RTOL = 5e-7  # OpenCV's float32 exp against np.exp: each within ~2e-7 of the exact value


def test_exp_in_place_is_within_np_exps_error():
    """OpenCV's vectorised exp (round two's model change for the haze transmission, the streak
    opacity and the guided filter's reference transmission): within 5e-7 relative of np.exp,
    exp(-inf) = 0, any shape (a last axis over OpenCV's 128 channels included), in place."""
    from weathergen.effects.util import exp_in_place

    rng = np.random.default_rng(34)
    for shape in ((1,), (7,), (13, 101), (512, 1024), (2, 3, 700)):
        x = (rng.random(shape, dtype=np.float32) - np.float32(0.9)) * np.float32(100.0)
        x.reshape(-1)[0] = -np.inf
        expected = np.exp(x)
        assert exp_in_place(x) is x
        np.testing.assert_allclose(x, expected, rtol=EXP_RTOL, atol=1e-37)
        assert x.reshape(-1)[0] == 0.0
    with pytest.raises(ValueError, match="C-contiguous float32"):
        exp_in_place(np.zeros((4, 6), np.float32)[:, ::2])
    with pytest.raises(ValueError, match="C-contiguous float32"):
        exp_in_place(np.zeros(3))


def test_transmission_and_airlight_sky_share_match_the_old_forms():
    """exp computed in the product's array (through OpenCV for float32 and integer distances:
    within np.exp's error; float64 bit-identical), and the sky share counted: the old values
    (the sky at +inf)."""
    from weathergen.effects.haze import estimate_airlight, transmission

    rng = np.random.default_rng(33)
    for h, w in SHAPES:
        d = rng.random((h, w)) * 300.0
        d.reshape(-1)[:: max(1, d.size // 7)] = np.inf
        for dist in (d, d.astype(np.float32), np.where(np.isinf(d), 10**6, d).astype(np.int32)):
            for beta in (0.0, 0.0123, 0.2):
                with np.errstate(invalid="ignore"):  # beta 0 x inf: NaN in both forms
                    new, old = transmission(dist, beta), _transmission_before(dist, beta)
                assert new.dtype == old.dtype
                if dist.dtype == np.float64:
                    assert new.tobytes() == old.tobytes()
                else:
                    np.testing.assert_allclose(new, old, rtol=EXP_RTOL, atol=1e-37)
        share = np.count_nonzero(np.isposinf(d)) / d.size
        assert share == _estimate_airlight_sky_share_before(d)
    image = rng.random((64, 100, 3), dtype=np.float32)
    dist = np.full((64, 100), 20.0)
    dist[0, :31] = np.inf  # 31 / 6400 of the frame: under 0.5 %, the dark channel
    assert np.array_equal(estimate_airlight(image, dist), _airlight_from_dark_channel(image))
    dist[0, 31] = np.inf  # 32 / 6400 = 0.5 % exactly: the sky's mean colour
    sky = np.isposinf(dist)
    assert np.array_equal(estimate_airlight(image, dist), image[sky].mean(axis=0))


def _airlight_from_dark_channel(img):
    import cv2

    dark = cv2.erode(img.min(axis=2), np.ones((15, 15), np.uint8))
    n = max(1, dark.size // 1000)
    brightest = np.argpartition(dark.ravel(), dark.size - n)[-n:]
    return img.reshape(-1, 3)[brightest].mean(axis=0).astype(np.float32)


def test_ray_length_factor_is_computed_once_per_camera():
    """The factor kept per intrinsics and size: the array the float64 formula gave,
    read-only, shared by cameras that differ in their optics or height only, another for
    another size."""
    from weathergen.camera import Camera

    cam = Camera(fx=721.5, fy=721.5, cx=609.6, cy=172.9, width=1242, height=375)
    x, y = cam.rays()
    before = np.sqrt(1.0 + x * x + y * y).astype(np.float32)
    factor = cam.ray_length_factor()
    assert factor.dtype == np.float32 and np.array_equal(factor, before)
    assert not factor.flags.writeable
    again = Camera(fx=721.5, fy=721.5, cx=609.6, cy=172.9, width=1242, height=375, height_m=1.4)
    assert again.with_optics(2.8, 3.0).ray_length_factor() is factor  # the same intrinsics
    small = cam.resized(621, 188)
    assert small.ray_length_factor().shape == (188, 621)
    depth = np.full((375, 1242), 10.0, np.float32)
    depth[0, 0] = 0.0
    dist = cam.ray_distance(depth)
    assert dist.flags.writeable and np.isinf(dist[0, 0]) and dist[1, 1] == 10.0 * factor[1, 1]


def _refined_distance_before(clean, distance_m):
    """weathergen.effects.compose.refined_distance before issue 30's round two (np.exp and
    np.log)."""
    from weathergen.effects.compose import REFERENCE_BETA
    from weathergen.effects.haze import GuidedFilter

    t_ref = np.exp(np.float32(-REFERENCE_BETA) * distance_m)
    t_ref = GuidedFilter(clean, radius=20, eps=1e-3)(t_ref)
    with np.errstate(divide="ignore"):
        out = -np.log(np.clip(t_ref, 0.0, 1.0)) / np.float32(REFERENCE_BETA)
    out[t_ref < 1e-6] = np.inf
    return out.astype(np.float32)


def test_refined_distance_with_opencvs_exp_and_log_is_within_their_error():
    """The refined distance through OpenCV's exp and log: the old one's +inf (the sky) where
    it had it, and its finite distances within 1e-5 relative (the transmission's few ulp over
    ln t; a metre at 100 km)."""
    from weathergen.effects.compose import refined_distance

    rng = np.random.default_rng(35)
    for h, w in ((40, 257), (128, 256), (512, 1024)):
        clean = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        dist = (rng.random((h, w), dtype=np.float32) * 200.0 + 1.0).astype(np.float32)
        dist[: h // 4] = np.inf
        new, old = refined_distance(clean, dist), _refined_distance_before(clean, dist)
        assert new.dtype == np.float32
        assert np.array_equal(np.isinf(new), np.isinf(old))
        finite = np.isfinite(old)
        np.testing.assert_allclose(new[finite], old[finite], rtol=1e-5, atol=1e-3)


def test_sky_pixels_gathered_with_compress_are_bit_identical():
    """np.compress over the flattened rows: the rows img[sky] gathered (2-D mask, 3-D image),
    so the airlight and the sky components' colours are the same bits; a distance map of
    another shape is refused as the boolean index refused it."""
    from weathergen.depth.sky import _component_colours
    from weathergen.effects.haze import estimate_airlight

    rng = np.random.default_rng(36)
    for h, w in SHAPES + [(512, 1024)]:
        img = rng.random((h, w, 3), dtype=np.float32)
        dist = np.where(rng.random((h, w)) < 0.4, np.inf, 10.0)
        dist[0, 0] = np.inf  # at least one sky pixel
        sky = np.isposinf(dist)
        old = img[sky].mean(axis=0).astype(np.float32)
        if sky.mean() >= 0.005:
            assert estimate_airlight(img, dist).tobytes() == old.tobytes()
        labels = rng.integers(0, 5, (h, w)).astype(np.int32)
        wanted = np.array([False, True, False, True, True])
        inside = wanted[labels]
        lab, pixels = labels[inside], img[inside]
        count = np.maximum(np.bincount(lab, minlength=5), 1)
        before = np.stack(
            [np.bincount(lab, pixels[:, c], minlength=5) / count for c in range(3)], 1
        )
        assert _component_colours(img, labels, 5, wanted).tobytes() == before.tobytes()
    with pytest.raises(ValueError, match="does not match"):
        estimate_airlight(np.zeros((8, 8, 3), np.float32), np.full((8, 9), np.inf))


def _sample_drops_before(camera, rate_mm_h, rng, z_min_m=0.2, z_max_m=40.0, min_width_px=0.35):
    """weathergen.effects.rain.sample_drops before round three (each drop's bin cubed anew)."""
    from weathergen.effects.rain import D_MAX_MM, MP_N0, Drops, mp_lambda

    lam = mp_lambda(rate_mm_h)
    f = np.sqrt(camera.fx * camera.fy)
    edges = np.arange(0.1, D_MAX_MM + 1e-9, 0.1)
    d_lo, d_hi = edges[:-1], edges[1:]
    d_mid = 0.5 * (d_lo + d_hi)
    per_m3 = MP_N0 / lam * (np.exp(-lam * d_lo) - np.exp(-lam * d_hi))
    z2 = np.minimum(z_max_m, f * d_mid * 1e-3 / min_width_px)
    z1 = np.minimum(z_min_m, z2)
    solid = (camera.width / camera.fx) * (camera.height / camera.fy) * 1.2 * 1.2
    counts = rng.poisson(per_m3 * (z2**3 - z1**3) / 3.0 * solid)
    n = int(counts.sum())
    bin_of = np.repeat(np.arange(d_mid.size), counts)
    d_mm = d_lo[bin_of] + rng.random(n) * 0.1
    a, b = z1[bin_of] ** 3, z2[bin_of] ** 3
    z = np.cbrt(a + rng.random(n) * (b - a))
    u = (rng.random(n) * 1.2 - 0.1) * camera.width - 0.5
    v = (rng.random(n) * 1.2 - 0.1) * camera.height - 0.5
    return Drops(u=u, v=v, z=z, d_mm=d_mm)


@pytest.mark.parametrize("rate", [2.0, 8.0, 80.0])
def test_drops_drawn_with_per_bin_cubes_are_bit_identical(rate):
    from weathergen.camera import Camera
    from weathergen.effects.rain import sample_drops

    for w, h in ((1024, 512), (97, 61)):
        cam = Camera(fx=0.58 * w, fy=1.9 * h, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
        new = sample_drops(cam, rate, np.random.default_rng(int(rate * w)))
        old = _sample_drops_before(cam, rate, np.random.default_rng(int(rate * w)))
        assert len(new) == len(old) > (0 if w < 1024 else 100)
        for name in ("u", "v", "z", "d_mm"):
            assert getattr(new, name).tobytes() == getattr(old, name).tobytes(), name


def test_row_dot_is_bit_identical_to_the_sum_and_norm_over_the_short_axis():
    from weathergen.effects.drops import row_dot

    rng = np.random.default_rng(37)
    for n in (1, 7, 8, 9, 1000, 300_001):
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) * 1e3
        assert row_dot(a, b).tobytes() == np.sum(a * b, axis=1).tobytes()
        assert np.sqrt(row_dot(a, a)).tobytes() == np.linalg.norm(a, axis=1).tobytes()
        normal = np.broadcast_to(np.array([0.1, -0.7, 0.7]), a.shape)
        assert row_dot(a, normal).tobytes() == np.sum(a * normal, axis=1).tobytes()


def test_drops_traced_with_row_dot_are_bit_identical_to_the_numpy_reductions(monkeypatch):
    """trace_drops with row_dot swapped for the reductions it replaced (np.sum over the short
    axis; np.linalg.norm is the square root of that sum) traces the same layers."""
    import weathergen.effects.drops as drops

    new = list(_drop_layers())
    monkeypatch.setattr(drops, "row_dot", lambda a, b: np.sum(a * b, axis=1))
    old = list(_drop_layers())
    for a, b in zip(new, old, strict=True):
        for name in ("map_x", "map_y", "shade", "mask", "covered"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name

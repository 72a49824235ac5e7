"""FrameRenderer against the physics it composes, not against itself: the streaks it draws are
where the streak layer says, the haze follows the ray distance off-axis, and the guided-filter
refinement moves the haze's edges onto the image's."""

from __future__ import annotations

import numpy as np
import pytest

from weathergen.camera import Camera
from weathergen.effects.compose import FrameRenderer
from weathergen.sampling import HazeParams, RainParams, VariantParams

# A wide-angle camera: at the corner a ray is 2.3 times longer than the z-depth.
WIDE = Camera(fx=100.0, fy=100.0, cx=159.5, cy=119.5, width=320, height=240, exposure_s=0.004)


def _variant(haze=None, rain=None) -> VariantParams:
    return VariantParams(0, 0, 0, 0, haze=haze, rain=rain, drops=None)


def _linear(x):
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _srgb(x):
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0) ** (1 / 2.4) - 0.055)


def test_streaks_are_composited_where_the_streak_layer_says():
    # A dark road 20 m away under a bright atmospheric light, a vanishing haze: the rendered
    # pixel is Garg & Nayar's linear-light blend I + alpha (E_drop - I), E_drop = 0.47 I + 0.47 A
    # (a uniform scene: its low-resolution environment is itself), computed here from scratch.
    cam = Camera(fx=300.0, fy=300.0, cx=127.5, cy=95.5, width=256, height=192, exposure_s=0.006)
    clean = np.full((192, 256, 3), 60, np.uint8)
    depth = np.full((192, 256), 20.0, np.float32)
    r = FrameRenderer(clean, depth, cam, refine_haze=False)
    vp = _variant(HazeParams(1e-9, (0.9, 0.9, 0.9)), RainParams("heavy", 90.0, 10.0, 0.006, 3))
    out, stats = r.render(vp)
    alpha = r.rain(vp.rain)[0][..., 0].astype(np.float64)
    assert stats["n_streaks"] > 50 and (alpha > 0.05).mean() > 0.002
    veil = np.exp(-0.312e-3 * 90.0**0.67 * r.distance.astype(np.float64))[..., None]
    bg = _linear(60 / 255 * veil + 0.9 * (1 - veil))  # the rain's own extinction toward A
    e_drop = np.maximum(0.47 * bg + 0.47 * _linear(0.9), bg)
    expected = _srgb(bg + alpha[..., None] * (e_drop - bg)) * 255
    np.testing.assert_allclose(out, np.broadcast_to(expected, out.shape), atol=1.01)
    assert out[alpha > 0.1].min() > out[alpha < 1e-4].max() + 5  # visibly there


def test_haze_transmission_follows_ray_distance_off_axis():
    # A black scene at z = 10 m everywhere under airlight 1: I = 1 - t, so t can be read back.
    # Along the ray l = z sqrt(1 + x^2 + y^2) is 2.3 z at the corner; z alone would give the
    # corner the centre's transmission.
    clean = np.zeros((240, 320, 3), np.uint8)
    depth = np.full((240, 320), 10.0, np.float32)
    beta = 0.05
    vp = _variant(HazeParams(beta, (1.0, 1.0, 1.0)))
    x = (np.arange(320) - WIDE.cx) / WIDE.fx
    y = (np.arange(240) - WIDE.cy) / WIDE.fy
    ray = 10.0 * np.sqrt(1 + x[None, :] ** 2 + y[:, None] ** 2)
    expected = 255 * (1 - np.exp(-beta * ray))
    for refine in (False, True):
        out = FrameRenderer(clean, depth, WIDE, refine_haze=refine).render(vp)[0][..., 0]
        np.testing.assert_allclose(out, expected, atol=8.0 if refine else 0.51)
        # refined on a flat guide, t is smoothed by two 41 px box means: 3 DN inside, 8 DN at
        # the borders
        inner = np.s_[40:-40, 40:-40]
        np.testing.assert_allclose(out[inner], expected[inner], atol=3.0 if refine else 0.51)
        assert out[0, 0] - out[120, 160] > 60  # the corner is far hazier than the centre


def test_guided_refinement_moves_haze_edges_onto_image_edges():
    # A near dark wall (5 m) in front of a bright far background (60 m); the image edge is at
    # column 100, but the coarse (16 px block) depth puts it at column 112.  Unrefined, the
    # 12 columns in between get the wall's transmission; refined, they follow the image (the
    # background's) and the haze edge sits on the image edge.
    cam = Camera(fx=300.0, fy=300.0, cx=127.5, cy=63.5, width=256, height=128)
    clean = np.full((128, 256, 3), 230, np.uint8)
    clean[:, :100] = 30
    depth = np.full((128, 256), 60.0, np.float32)
    depth[:, :112] = 5.0
    vp = _variant(HazeParams(0.03, (0.8, 0.8, 0.8)))
    row = 64
    f = cam.ray_length_factor()[row]
    t_near, t_far = np.exp(-0.03 * 5.0 * f), np.exp(-0.03 * 60.0 * f)
    for refine, edge in ((False, 112), (True, 100)):
        r = FrameRenderer(clean, depth, cam, refine_haze=refine)
        t = np.exp(-0.03 * r.haze_distance[row])
        share = (t - t_far) / (t_near - t_far)  # 1 = the wall's transmission, 0 = the far one's
        assert int(np.argmax(np.abs(np.diff(share)))) + 1 == edge, refine
        assert np.abs(share[edge] - share[edge - 1]) > 0.4
    plain = FrameRenderer(clean, depth, cam, refine_haze=False).render(vp)[0]
    refined = FrameRenderer(clean, depth, cam, refine_haze=True).render(vp)[0]
    assert np.abs(plain[:, 101:111].astype(int) - refined[:, 101:111]).mean() > 5


def test_rain_veil_keeps_a_real_skys_texture_and_the_facade_below_it():
    """Rain alone (no haze draw): the sky keeps its clouds (A(x) = J(x) along sky rays) and a
    facade at the top of the frame is veiled toward the sky's mean, not replaced by it."""
    rng = np.random.default_rng(0)
    cam = Camera(fx=200.0, fy=200.0, cx=63.5, cy=31.5, width=128, height=64)
    img = np.full((64, 128, 3), 80, np.uint8)
    img[:20, 64:] = np.clip(200 + rng.normal(0, 12, (20, 64, 3)), 0, 255)  # cloudy sky
    img[:20, :64] = np.clip(60 + rng.normal(0, 15, (20, 64, 3)), 0, 255)  # textured facade
    depth = np.full((64, 128), 12.0, np.float32)
    depth[:20, 64:] = np.inf
    r = FrameRenderer(img, depth, cam, refine_haze=False)
    vp = VariantParams(0, 0, 0, 0, None, RainParams("heavy", 100.0, 0.0, 0.002, 1), None)
    veiled, airlight = r.veiled(vp)
    sky, facade = veiled[:20, 64:] * 255, veiled[:20, :64] * 255
    np.testing.assert_allclose(sky, img[:20, 64:], atol=1e-3)
    np.testing.assert_allclose(airlight, img[:20, 64:].reshape(-1, 3).mean(0) / 255, atol=1e-4)
    t = np.exp(-0.312e-3 * 100.0**0.67 * 12.0 * np.sqrt(1 + ((np.arange(64) - 63.5) / 200) ** 2))
    assert facade.std() == pytest.approx(img[:20, :64].std() * t.mean(), rel=0.02)

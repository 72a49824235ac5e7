import cv2
import numpy as np
import pytest

from weathergen import rain_streaks
from weathergen.camera import Camera
from weathergen.effects.rain import (
    mp_lambda,
    number_density,
    rain_layer,
    sample_drops,
    streak_image_angle_deg,
    terminal_speed,
)

CAM = Camera(fx=300.0, fy=300.0, cx=127.5, cy=95.5, width=256, height=192, exposure_s=0.006)


def test_marshall_palmer_and_atlas_laws():
    assert mp_lambda(1.0) == pytest.approx(4.1)
    assert number_density(10.0) == pytest.approx(8000 / mp_lambda(10.0), rel=1e-3)
    assert terminal_speed(np.array([2.0]))[0] == pytest.approx(9.65 - 10.3 * np.exp(-1.2))
    assert np.all(np.diff(terminal_speed(np.linspace(0.5, 5, 10))) > 0)


def test_drop_count_and_depths_follow_density_times_frustum_volume():
    z1, z2 = 0.5, 4.0
    d = sample_drops(
        CAM, 50.0, np.random.default_rng(0), z_min_m=z1, z_max_m=z2, min_width_px=1e-4, margin=0.0
    )
    volume = (z2**3 - z1**3) / 3 * (CAM.width / CAM.fx) * (CAM.height / CAM.fy)
    expected = number_density(50.0, 0.1, 6.0) * volume
    assert len(d) == pytest.approx(expected, rel=0.03)
    # Uniform in volume: half the drops lie nearer than the cube-root midpoint.
    z_half = ((z1**3 + z2**3) / 2) ** (1 / 3)
    assert (d.z < z_half).mean() == pytest.approx(0.5, abs=0.02)
    assert d.z.min() >= z1 and d.z.max() <= z2 and d.d_mm.max() <= 6.0
    # Diameters follow Marshall-Palmer: mean of the exponential truncated to [0.1, 6] mm.
    lam = mp_lambda(50.0)
    assert d.d_mm.mean() == pytest.approx(0.1 + 1 / lam, rel=0.05)


def structure_angle(alpha: np.ndarray) -> float:
    """Dominant orientation of a layer from its structure tensor, degrees from vertical.

    The layer is smoothed first (sigma 2 px): gradients of thin aliased lines are biased.
    """
    smooth = cv2.GaussianBlur(alpha.astype(np.float32), (0, 0), 2.0)
    gy, gx = np.gradient(smooth.astype(np.float64))
    jxx, jyy, jxy = (gx * gx).sum(), (gy * gy).sum(), (gx * gy).sum()
    grad_angle = 0.5 * np.arctan2(2 * jxy, jxx - jyy)  # direction of the dominant gradient
    streak = grad_angle + np.pi / 2  # streaks run across the gradient
    ang = np.degrees(np.arctan2(np.cos(streak), np.sin(streak)))  # from the vertical axis
    return float((ang + 90) % 180 - 90)


@pytest.mark.parametrize("angle", [-25.0, 0.0, 20.0])
def test_streak_direction_matches_sampled_angle(angle):
    dist = np.full((192, 256), np.inf, np.float32)
    alpha, _ = rain_layer(CAM, dist, 80.0, angle, np.random.default_rng(1), exposure_s=0.02)
    measured = structure_angle(alpha)
    assert measured == pytest.approx(streak_image_angle_deg(CAM, angle), abs=3.0)


def test_image_angle_accounts_for_anisotropic_pixels():
    cam = Camera(fx=600.0, fy=300.0, cx=0, cy=0, width=10, height=10)
    assert streak_image_angle_deg(cam, 45.0) == pytest.approx(np.degrees(np.arctan(2.0)))


def test_heavy_rain_covers_more_pixels_than_light():
    dist = np.full((192, 256), 50.0, np.float32)
    light, _ = rain_layer(CAM, dist, 10.0, 5.0, np.random.default_rng(2))
    heavy, _ = rain_layer(CAM, dist, 90.0, 5.0, np.random.default_rng(2))
    assert (heavy > 0.01).mean() > 2 * (light > 0.01).mean()


def test_drops_behind_surfaces_are_hidden():
    far = np.full((192, 256), np.inf, np.float32)
    wall = far.copy()
    wall[:, 128:] = 0.2  # a surface at the nearest drop depth hides the right half's drops
    a, _ = rain_layer(CAM, far, 60.0, 0.0, np.random.default_rng(3))
    b, _ = rain_layer(CAM, wall, 60.0, 0.0, np.random.default_rng(3))
    assert b[:, 140:].sum() < 0.1 * a[:, 140:].sum()
    assert b[:, :110].sum() == pytest.approx(a[:, :110].sum(), rel=0.05)


def test_streaks_are_brighter_than_the_background_and_deterministic():
    img = np.full((192, 256, 3), 60, np.uint8)
    img[:20] = 220  # a bright sky: the drops' wide field of view sees it
    dist = np.full((192, 256), 30.0, np.float32)
    out1 = rain_streaks(img, dist, CAM, 50.0, 10.0, np.random.default_rng(4))
    out2 = rain_streaks(img, dist, CAM, 50.0, 10.0, np.random.default_rng(4))
    np.testing.assert_array_equal(out1, out2)
    assert out1.dtype == np.uint8
    assert out1[20:].min() >= 60 and out1[20:].max() > 64
    assert (out1[20:] > 61).mean() > 0.01


def test_no_rain_no_streaks():
    a, s = rain_layer(CAM, np.full((192, 256), 10.0, np.float32), 0.0, 0.0, np.random.default_rng())
    assert s["n_streaks"] == 0 and not a.any()


def _srgb(x):
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0) ** (1 / 2.4) - 0.055)


def _linear(x):
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _predicted_visible_fraction(cam, rate, exposure, alpha_min, z_min=0.2, z_max=40.0):
    """Expected share of the frame covered by streaks whose time-averaged coverage exceeds
    alpha_min, by direct integration of Marshall-Palmer drops over the frustum (no blur, no
    overlap): per pixel and metre of depth there are N(D) z^2 / (fx fy) drops, each drawing a
    track (L + w) px long and max(w, 1) px wide, covered for a fraction pi/4 w^2 / (L max(w, 1))
    of the exposure (w = f D / z, L = f v T / z)."""
    lam = 4.1 * rate**-0.21
    f = np.sqrt(cam.fx * cam.fy)
    d = np.arange(0.05, 6.0, 0.1)[:, None]
    z = np.linspace(z_min, z_max, 4000)[None, :]
    w = f * d * 1e-3 / z
    track = f * (9.65 - 10.3 * np.exp(-0.6 * d)) * exposure / z
    cover = np.pi / 4 * w * w / (track * np.maximum(w, 1.0))
    area = (track + w) * np.maximum(w, 1.0)
    n = 8000.0 * np.exp(-lam * d) * 0.1 * z * z / (cam.fx * cam.fy) * (z[0, 1] - z[0, 0])
    return 1.0 - np.exp(-(n * area * (cover > alpha_min)).sum())


def test_heavy_rain_is_visible_over_a_dark_road_under_a_bright_sky():
    # KITTI's camera at full size, 2 ms exposure; a dark road (60 DN) 20 m away, a bright sky
    # (0.85 of full scale, the drop's wide field of view sees it). Blended in linear light, a
    # streak changes the road by > 10 DN where its coverage exceeds alpha_10 ~ 0.053.
    from weathergen.camera import kitti_like
    from weathergen.effects.rain import composite_streaks
    from weathergen.effects.util import expand3

    cam = kitti_like()
    road = np.full((cam.height, cam.width, 3), 60 / 255, np.float32)
    dist = np.full((cam.height, cam.width), 20.0, np.float32)
    lb = _linear(60 / 255)
    e_drop = 0.47 * lb + 0.47 * _linear(0.85)
    alpha_10 = (_linear(70 / 255) - lb) / (e_drop - lb)
    seen = {}
    for rate in (15.0, 75.0):
        alpha, _ = rain_layer(cam, dist, rate, 0.0, np.random.default_rng(0), exposure_s=0.002)
        out = composite_streaks(road, expand3(alpha), (0.85, 0.85, 0.85))
        seen[rate] = float(((out - road).max(axis=2) * 255 > 10).mean())
        predicted = _predicted_visible_fraction(cam, rate, 0.002, alpha_10)
        # Blur (drop width, defocus) lowers the peaks, so the render sees less than the bound.
        assert 0.25 * predicted < seen[rate] < 1.2 * predicted, (rate, seen[rate], predicted)
    assert seen[75.0] > 0.01  # ~4.6 % (the bound: 10 %); 8-bit blending gave 0.7 %
    assert seen[75.0] > 3 * seen[15.0]


def test_the_sky_keeps_its_own_radiance_under_rain_alone():
    """The veil toward one airlight flattened the sky to one colour (std 0 where the clean
    sky spans R 120-186); a sky ray's airlight is what it shows, so only streaks change it."""
    img = np.full((192, 256, 3), 60, np.uint8)
    cols = np.linspace(120, 186, 256).astype(np.uint8)
    img[:40] = cols[None, :, None]  # a sky with a gradient, as a real one has clouds
    dist = np.full((192, 256), 30.0, np.float32)
    dist[:40] = np.inf
    out = rain_streaks(img, dist, CAM, 20.0, 10.0, np.random.default_rng(5))
    alpha, _ = rain_layer(CAM, dist, 20.0, 10.0, np.random.default_rng(5))
    clear = (alpha[:40] < 1e-4)[..., None].repeat(3, axis=2)
    assert clear.mean() > 0.5
    np.testing.assert_array_equal(out[:40][clear], img[:40][clear])
    assert out[:40, :, 0].std() > 0.9 * img[:40, :, 0].std()
    assert np.abs(out[60:].astype(int) - 60).max() > 0  # the scene below is veiled / streaked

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
    wall[:, 128:] = 0.5  # a surface 0.5 m away hides almost every drop on the right half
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

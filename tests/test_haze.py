import numpy as np
import pytest

from weathergen import haze
from weathergen.effects.haze import (
    GuidedFilter,
    beta_from_visibility,
    rain_extinction,
    transmission,
    visibility_m,
)


def test_haze_is_exact_scattering_model_on_float_input(square_camera, rng):
    j = rng.random((96, 160, 3))
    z = rng.uniform(1, 200, (96, 160))
    dist = square_camera.ray_distance(z).astype(np.float64)
    beta, a = 0.02, np.array([0.8, 0.85, 0.9])
    t = np.exp(-beta * dist)[..., None]
    np.testing.assert_allclose(haze(j, dist, beta, a), j * t + a * (1 - t), rtol=0, atol=1e-12)
    j32 = j.astype(np.float32)
    np.testing.assert_allclose(haze(j32, dist, beta, a), j * t + a * (1 - t), atol=2e-6)


def test_haze_by_hand_values():
    """Numbers worked out by hand: beta 0.02 over 50 m is one optical depth, t = 1 / e =
    0.367879; a pixel of 0.2 under airlight 0.9 becomes 0.2 t + 0.9 (1 - t) = 0.642485.  At zero
    distance the image is untouched; over 200 m (t = e^-4 = 0.018316) it is 0.887179."""
    j = np.full((1, 3, 3), 0.2)
    dist = np.array([[50.0, 0.0, 200.0]])
    out = haze(j, dist, 0.02, 0.9)
    np.testing.assert_allclose(out[0, :, 0], [0.642485, 0.2, 0.887179], atol=1e-6)
    assert (out == out[..., :1]).all()  # the same in every channel


def test_transmission_matches_exponential_law_and_falls_with_distance():
    d = np.linspace(0, 500, 101)
    t = transmission(d, 0.01)
    np.testing.assert_allclose(t, np.exp(-0.01 * d), rtol=1e-6)
    assert np.all(np.diff(t) < 0)
    assert transmission(np.array([np.inf]), 0.01)[0] == 0.0


def test_ray_distance_exceeds_depth_off_axis(square_camera):
    z = np.full((96, 160), 10.0, np.float32)
    l = square_camera.ray_distance(z)
    assert l[47, 79] == pytest.approx(10.0, rel=1e-4)
    corner = np.sqrt(1 + (79.5 / 120) ** 2 + (47.5 / 120) ** 2) * 10
    assert l[0, 0] == pytest.approx(corner, rel=1e-5)


def test_sky_turns_to_airlight_and_haze_brightens_far_pixels(square_camera):
    j = np.zeros((96, 160, 3), np.float32)
    z = np.full((96, 160), np.inf, np.float32)
    z[48:] = 5.0
    out = haze(j, square_camera.ray_distance(z), 0.05, 0.9)
    np.testing.assert_allclose(out[:48], 0.9, atol=1e-6)
    assert out[48:].mean() < 0.9 * (1 - np.exp(-0.05 * 5.0)) + 0.02


def test_uint8_round_trip_keeps_dtype(square_camera, rng):
    img = rng.integers(0, 256, (96, 160, 3), dtype=np.uint8)
    out = haze(img, np.zeros((96, 160), np.float32), 0.01, 0.8)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, img)


def test_visibility_and_rain_extinction():
    assert visibility_m(0.01) == pytest.approx(299.57, rel=1e-4)
    assert beta_from_visibility(visibility_m(0.02)) == pytest.approx(0.02)
    assert rain_extinction(10) == pytest.approx(0.312e-3 * 10**0.67)
    assert rain_extinction(0) == 0.0


def test_guided_filter_removes_blocks_but_keeps_image_edges():
    guide = np.zeros((64, 128, 3), np.uint8)
    guide[:, 64:] = 255
    blocky = np.kron(np.random.default_rng(0).random((8, 16)), np.ones((8, 8))).astype(np.float32)
    blocky[:, :64] = 0.2
    blocky[:, 64:] = 0.8 + 0.1 * (blocky[:, 64:] - 0.5)
    out = GuidedFilter(guide, radius=8, eps=1e-3, subsample=1)(blocky)
    assert np.std(out[:, 70:]) < np.std(blocky[:, 70:])
    assert out[:, 60].mean() < 0.35 and out[:, 68].mean() > 0.65


def test_airlight_comes_from_the_sky_not_the_top_rows():
    from weathergen.effects.haze import estimate_airlight

    img = np.full((40, 60, 3), 0.2, np.float32)
    img[:10, :30] = (0.1, 0.3, 0.3)  # a dark teal facade at the top left
    img[:10, 30:] = (0.8, 0.85, 0.95)  # the sky at the top right
    dist = np.full((40, 60), 15.0, np.float32)
    dist[:10, 30:] = np.inf
    np.testing.assert_allclose(estimate_airlight(img, dist), (0.8, 0.85, 0.95), atol=1e-5)
    # No sky in view: the brightest 0.1 % of the dark channel (He et al.).
    img[15:38, 30:55] = 0.9  # bright haze over a patch wider than the 15 px erosion
    np.testing.assert_allclose(estimate_airlight(img, np.full((40, 60), 15.0)), 0.9, atol=1e-6)

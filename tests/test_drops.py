import numpy as np
import pytest

from weathergen import lens_drops
from weathergen.camera import Camera
from weathergen.effects.drops import DropGeometry, apply_drops, trace_drops

CAM = Camera(fx=400.0, fy=400.0, cx=159.5, cy=119.5, width=320, height=240)


def one_drop(radius_mm=3.0, tau_deg=40.0, x=0.0, y=0.0) -> DropGeometry:
    return DropGeometry(
        x=np.array([x]),
        y=np.array([y]),
        radius_m=np.array([radius_mm * 1e-3]),
        contact_angle_rad=np.radians([tau_deg]),
    )


def test_footprint_projects_with_the_intrinsics():
    layer = trace_drops(CAM, one_drop(3.0), glass_distance_m=0.2, background_m=6.0)
    rows, cols = np.nonzero(layer.mask)
    r_px = 400 * 3e-3 / 0.2  # f r_g / M
    assert cols.max() - cols.min() + 1 == pytest.approx(2 * r_px, abs=2)
    assert rows.mean() == pytest.approx(119.5, abs=0.6) and cols.mean() == pytest.approx(
        159.5, abs=0.6
    )


def test_view_through_a_drop_is_vertically_inverted_and_minified():
    layer = trace_drops(CAM, one_drop(3.0), glass_distance_m=0.2, background_m=6.0)
    inside = (layer.mask > 0) & (layer.shade > 0.5)
    v, u = np.nonzero(inside)
    src_v, src_u = layer.map_y[inside], layer.map_x[inside]
    slope_v = np.polyfit(v, src_v, 1)[0]
    slope_u = np.polyfit(u, src_u, 1)[0]
    assert slope_v < -1.0 and slope_u < -1.0  # inverted (negative) and minified (|slope| > 1)

    scene = np.repeat(np.linspace(1.0, 0.0, 240, dtype=np.float32)[:, None], 320, axis=1)
    img = np.repeat(scene[..., None], 3, axis=2)
    out = apply_drops(img, layer)
    col = out[:, 160, 0]
    top, bottom = col[v.min() + 3], col[v.max() - 3]
    assert top < bottom  # the scene gets darker downward; inside the drop it gets brighter


def test_flat_drop_barely_refracts_and_bigger_angle_bends_more():
    small = trace_drops(CAM, one_drop(3.0, tau_deg=5.0), 0.2, 6.0)
    steep = trace_drops(CAM, one_drop(3.0, tau_deg=45.0), 0.2, 6.0)
    m = (small.mask > 0) & (steep.mask > 0)
    v, _ = np.nonzero(m)
    dev_small = np.abs(small.map_y[m] - v).mean()
    dev_steep = np.abs(steep.map_y[m] - v).mean()
    assert dev_steep > 3 * dev_small


def test_rim_is_darker_than_the_centre():
    layer = trace_drops(CAM, one_drop(4.0), 0.2, 6.0)
    v, u = np.nonzero(layer.mask)
    r = np.hypot(v - 119.5, u - 159.5)
    r_px = r.max()
    assert (
        layer.shade[v[r > 0.93 * r_px], u[r > 0.93 * r_px]].mean()
        < layer.shade[v[r < 0.5 * r_px], u[r < 0.5 * r_px]].mean()
    )


def test_lens_drops_is_deterministic_and_keeps_dtype():
    img = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    a = lens_drops(img, CAM, np.random.default_rng(5), n_drops=20)
    b = lens_drops(img, CAM, np.random.default_rng(5), n_drops=20)
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.uint8 and (a != img).any()
    assert np.array_equal(lens_drops(img, CAM, np.random.default_rng(5), n_drops=0), img)


def test_tilted_windscreen_still_inverts():
    layer = trace_drops(CAM, one_drop(3.0), glass_distance_m=0.2, background_m=6.0, tilt_deg=40)
    inside = (layer.mask > 0) & (layer.shade > 0.5)
    v, _ = np.nonzero(inside)
    assert np.polyfit(v, layer.map_y[inside], 1)[0] < 0

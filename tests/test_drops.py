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


def _refract(d: np.ndarray, normal: np.ndarray, n1: float, n2: float) -> np.ndarray | None:
    """Vector Snell's law for one unit ray ``d`` at a unit ``normal`` on the ray's side of
    travel (d . normal > 0): the tangential part scales by n1 / n2; None on total internal
    reflection."""
    cos_i = float(d @ normal)
    tangential = d - cos_i * normal
    t = (n1 / n2) * tangential
    s2 = float(t @ t)
    if s2 >= 1.0:
        return None
    return t + np.sqrt(1.0 - s2) * normal


def _trace_one(cam, u, v, centre, r_g, tau, glass_m, background_m, tilt_deg):
    """Where pixel (u, v) looks through one drop, by hand: the pixel ray meets the glass plane,
    refracts air -> glass (n 1.5) -> water (n 1.333) there, crosses the water to the spherical
    cap (sphere of radius r_g / sin(tau), centre R cos(tau) on the camera side of the glass),
    refracts water -> air at the cap's outward normal and meets the background plane z = B,
    re-projected with K.  None if the ray misses the footprint or is totally reflected."""
    psi = np.radians(tilt_deg)
    n = np.array([0.0, -np.sin(psi), np.cos(psi)])  # toward the scene
    d = np.linalg.solve(cam.K, [u, v, 1.0])
    d /= np.linalg.norm(d)
    p = d * (glass_m * n[2]) / (d @ n)  # the plane through (0, 0, M)
    if np.linalg.norm(p - centre) >= r_g:
        return None
    d_glass = _refract(d, n, 1.0, 1.5)
    d_water = _refract(d_glass, n, 1.5, 1.333)
    radius = r_g / np.sin(tau)
    c = centre - radius * np.cos(tau) * n
    # |p + s d - c| = R, the exit (larger) root: p lies inside the sphere
    oc = p - c
    b = d_water @ oc
    s = -b + np.sqrt(b * b - (oc @ oc - radius * radius))
    q = p + s * d_water
    d_air = _refract(d_water, (q - c) / radius, 1.333, 1.0)
    if d_air is None or d_air[2] <= 0:
        return None
    hit = q + (background_m - q[2]) / d_air[2] * d_air
    uvw = cam.K @ hit
    return uvw[0] / uvw[2], uvw[1] / uvw[2]


@pytest.mark.parametrize("tilt", [0.0, 35.0])
def test_off_axis_drop_refracts_like_an_independent_ray_trace(tilt):
    """A drop at (0.07, 0.05) m on the glass, far off the optical axis: every covered pixel's
    source pixel agrees with the hand-traced ray within 1 px (dropping either refraction or
    putting the sphere's centre on the scene side moves it by tens of pixels)."""
    glass, background, r_g, tau = 0.2, 6.0, 3e-3, np.radians(40.0)
    layer = trace_drops(CAM, one_drop(3.0, 40.0, x=0.07, y=0.05), glass, background, tilt)
    psi = np.radians(tilt)
    e_y = np.cross([0.0, -np.sin(psi), np.cos(psi)], [1.0, 0.0, 0.0])
    centre = np.array([0.0, 0.0, glass]) + 0.07 * np.array([1.0, 0.0, 0.0]) + 0.05 * e_y
    v, u = np.nonzero(layer.mask)
    assert u.min() > 240 and v.min() > 150  # well off-axis (the centre is at 159.5, 119.5)
    errors, seen_through = [], 0
    for vi, ui in zip(v, u, strict=True):
        ref = _trace_one(CAM, float(ui), float(vi), centre, r_g, tau, glass, background, tilt)
        if ref is None:
            assert layer.shade[vi, ui] == 0.0  # lost rays are dark
            continue
        seen_through += 1
        errors.append(np.hypot(layer.map_x[vi, ui] - ref[0], layer.map_y[vi, ui] - ref[1]))
    assert seen_through > 0.7 * len(u)  # the rest: total internal reflection
    errors = np.array(errors)
    print(f"tilt {tilt}: {seen_through} px, error mean {errors.mean():.3f} max {errors.max():.3f}")
    assert errors.max() < 1.0, (errors.mean(), errors.max())
    # and it is a real refraction: each pixel looks far from where it points
    assert np.abs(layer.map_x[v, u] - u).mean() > 20


def test_meniscus_darkens_the_rim_by_the_given_fraction():
    """The contact-line meniscus takes ``rim_darkening * m^2`` of the light, m rising from 0 to 1
    over the outer ``rim_width`` of the footprint: the same drop traced with and without it
    differs exactly by that factor (Fresnel and total internal reflection alone would leave
    the ratio at 1)."""
    geom = one_drop(4.0)
    with_rim = trace_drops(CAM, geom, 0.2, 6.0, rim_width=0.2, rim_darkening=0.6)
    without = trace_drops(CAM, geom, 0.2, 6.0, rim_width=0.2, rim_darkening=0.0)
    v, u = np.nonzero((with_rim.mask > 0) & (without.shade > 0.05))
    d = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u, float)], 1)
    rho = np.hypot(d[:, 0], d[:, 1]) * 0.2 / 4e-3  # where the ray meets the glass, / r_g
    m = np.clip((rho - 0.8) / 0.2, 0.0, 1.0)
    ratio = with_rim.shade[v, u] / without.shade[v, u]
    np.testing.assert_allclose(ratio, 1.0 - 0.6 * m**2, atol=1e-5)
    assert ratio[rho > 0.95].mean() < 0.6 and (ratio[rho < 0.75] == 1.0).all()


def _fresnel_by_angles(theta_i: float, n1: float, n2: float) -> float:
    """Unpolarised Fresnel power transmittance written with the angles (Hecht, eqs. 4.42-4.43):
    R_s = sin^2(ti - tt) / sin^2(ti + tt), R_p = tan^2(ti - tt) / tan^2(ti + tt), T = 1 - the mean;
    at normal incidence both reflectances are ((n1 - n2) / (n1 + n2))^2."""
    s = n1 / n2 * np.sin(theta_i)
    if s >= 1.0:
        return 0.0
    theta_t = np.arcsin(s)
    if theta_i < 1e-6:
        r = ((n1 - n2) / (n1 + n2)) ** 2
        return 1.0 - r
    r_s = np.sin(theta_i - theta_t) ** 2 / np.sin(theta_i + theta_t) ** 2
    r_p = np.tan(theta_i - theta_t) ** 2 / np.tan(theta_i + theta_t) ** 2
    return 1.0 - 0.5 * (r_s + r_p)


def test_drop_shade_is_the_fresnel_transmittance_of_both_surfaces():
    """Without the meniscus a drop passes exactly T_glass(air -> water) x T_cap(water -> air) of
    the light, with each T the unpolarised Fresnel transmittance at that surface's incidence
    angle (traced here by hand).  At the centre of an on-axis drop both are normal incidence:
    (1 - ((1.333 - 1) / 2.333)^2)^2 = 0.9597 (a sum of the two reflectances instead of their
    mean gives 0.920, ~10 DN darker)."""
    cam = Camera(fx=400.0, fy=400.0, cx=160.0, cy=120.0, width=320, height=240)
    glass, r_g, tau_deg = 0.2, 3e-3, 40.0
    layer = trace_drops(cam, one_drop(3.0, tau_deg), glass, 6.0, rim_darkening=0.0)
    t_normal = 1.0 - ((1.333 - 1.0) / (1.333 + 1.0)) ** 2
    assert layer.shade[120, 160] == pytest.approx(t_normal**2, abs=1e-6)
    assert t_normal**2 == pytest.approx(0.9597, abs=1e-4)
    tau = np.radians(tau_deg)
    radius = r_g / np.sin(tau)
    centre_s = np.array([0.0, 0.0, glass - radius * np.cos(tau)])
    v, u = np.nonzero(layer.mask)
    checked = 0
    for vi, ui in zip(v, u, strict=True):
        d = np.array([(ui - cam.cx) / cam.fx, (vi - cam.cy) / cam.fy, 1.0])
        d /= np.linalg.norm(d)
        p = d * glass / d[2]
        if np.hypot(p[0], p[1]) >= 0.97 * r_g:
            continue  # the footprint's edge: left to the rim tests
        theta_in = np.arccos(d[2])
        d_w = _refract(d, np.array([0.0, 0.0, 1.0]), 1.0, 1.333)
        oc = p - centre_s
        b = d_w @ oc
        q = p + (-b + np.sqrt(b * b - (oc @ oc - radius * radius))) * d_w
        m = (q - centre_s) / radius
        theta_out = np.arccos(np.clip(d_w @ m, -1.0, 1.0))
        t_out = _fresnel_by_angles(theta_out, 1.333, 1.0)
        want = _fresnel_by_angles(theta_in, 1.0, 1.333) * t_out
        assert layer.shade[vi, ui] == pytest.approx(want, abs=1e-5), (vi, ui)
        checked += 1
    assert checked > 80

"""Raindrops on a glass plane in front of the lens (Roser & Geiger 2009; Halimeh & Roser 2009).

Each drop is a spherical cap on the outer face of a glass plane at distance M (metres) in front
of the camera, tilted by psi about the camera's x axis (0 = a lens cover, 30-45 degrees = a
windscreen). A cap with footprint radius r_g and contact angle tau belongs to a sphere of radius
R = r_g / sin(tau) whose centre lies R cos(tau) behind the glass. Every pixel ray that meets a
footprint is traced: it refracts into the water at the glass (Snell, n = 1.0 -> 1.333; a thin
parallel glass sheet does not change the direction), leaves through the sphere (1.333 -> 1.0,
total internal reflection past the critical angle), travels to a fronto-parallel background
plane at distance B and is re-projected with the intrinsics. The drop therefore shows an
inverted, minified view of the scene. Fresnel transmittance at both interfaces attenuates it,
rays lost to total internal reflection and the steep meniscus at the contact line make the dark
rim, and the whole layer is defocused by the thin-lens circle of confusion at distance M: a
Gaussian whose per-axis standard deviation is that of the uniform blur disc, sigma = c / 4 for a
disc of diameter c (:func:`defocus_sigma_px`). With a dash camera's lens (f/1.6-f/2.8 focused
near the hyperfocal distance) c is several to tens of pixels and a drop is a soft blob; at f/6
focused at 6 m it is a crisp bead.

Tracing is done once per drop layer (:func:`trace_drops`) and applied to any number of images
with one ``cv2.remap`` each and the defocus blurred only over the boxes it reaches
(:func:`defocus_regions`, :mod:`weathergen.effects.sparse_blur`; :func:`apply_drops`); the same
traced layer seen through another lens (f-number, focus) is :func:`refocus` (the trace does not
depend on them).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import cv2
import numpy as np

from weathergen.camera import Camera
from weathergen.effects.sparse_blur import blur_reach_px, support_boxes
from weathergen.effects.util import expand3, keeps_dtype

N_WATER = 1.333
WHOLE_FRAME_SHARE = 0.5  # drop boxes covering more of the frame: one box, the whole frame


@dataclass
class DropGeometry:
    """Drops on the glass: centres (x, y) in metres in the glass plane's frame (x right, y down
    along the glass), footprint radius (m) and contact angle (radians) per drop."""

    x: np.ndarray
    y: np.ndarray
    radius_m: np.ndarray
    contact_angle_rad: np.ndarray

    def __len__(self) -> int:
        return int(self.x.size)


@dataclass
class DefocusRegion:
    """One box (y0, y1, x0, x1) of the frame that the defocused drop layer is confined to
    (:func:`~weathergen.effects.sparse_blur.support_boxes`): which covered pixels lie in it
    (``members``, positions in :attr:`DropLayer.covered`), their flat indices within the box
    (``local``) and 1 - defocused mask over the box, (y1 - y0) x (x1 - x0) x 3 (``keep3``)."""

    box: tuple[int, int, int, int]
    members: np.ndarray
    local: np.ndarray
    keep3: np.ndarray


@dataclass
class DropLayer:
    """A traced drop layer: where each pixel looks (map_x, map_y), how much light the drop
    passes (``shade``, 0-1) and which pixels are covered (``mask``), all H x W float32, the
    defocus blur sigma in pixels, and what compositing reuses for every image: the flat indices
    of covered pixels and the boxes the defocused layer is confined to (``regions``, computed
    on first use: a layer traced once and seen through other lenses never needs its own; the
    image is untouched outside them)."""

    map_x: np.ndarray
    map_y: np.ndarray
    shade: np.ndarray
    mask: np.ndarray
    blur_sigma_px: float
    covered: np.ndarray

    @functools.cached_property
    def regions(self) -> tuple[DefocusRegion, ...]:
        """:func:`defocus_regions` of this layer's mask at its blur."""
        return defocus_regions(self.mask, self.covered, self.blur_sigma_px)


def _plane(glass_distance_m: float, tilt_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Glass plane normal n (toward the scene), in-plane axes e_x, e_y; passes through (0,0,M)."""
    psi = np.radians(tilt_deg)
    n = np.array([0.0, -np.sin(psi), np.cos(psi)])
    e_x = np.array([1.0, 0.0, 0.0])
    e_y = np.cross(n, e_x)
    return n, e_x, e_y


def sample_geometry(
    camera: Camera,
    rng: np.random.Generator,
    n_drops: int,
    glass_distance_m: float,
    radius_mm: tuple[float, float] = (1.5, 4.0),
    contact_angle_deg: tuple[float, float] = (30.0, 45.0),
    tilt_deg: float = 0.0,
) -> DropGeometry:
    """Place ``n_drops`` drops uniformly over the part of the glass the camera sees."""
    x0, x1, y0, y1 = visible_glass(camera, glass_distance_m, tilt_deg)
    x = rng.uniform(x0, x1, n_drops)
    y = rng.uniform(y0, y1, n_drops)
    r = rng.uniform(radius_mm[0], radius_mm[1], n_drops) * 1e-3
    tau = np.radians(rng.uniform(contact_angle_deg[0], contact_angle_deg[1], n_drops))
    return DropGeometry(x=x, y=y, radius_m=r, contact_angle_rad=tau)


def visible_glass(
    camera: Camera, glass_distance_m: float, tilt_deg: float = 0.0
) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max), metres in the glass plane's frame: the rectangle of the
    glass that the image corners see (where :func:`sample_geometry` places drops)."""
    n, e_x, e_y = _plane(glass_distance_m, tilt_deg)
    corners = np.array(
        [
            [-0.5, -0.5],
            [camera.width - 0.5, -0.5],
            [-0.5, camera.height - 0.5],
            [camera.width - 0.5, camera.height - 0.5],
        ]
    )
    d = np.stack(
        [
            (corners[:, 0] - camera.cx) / camera.fx,
            (corners[:, 1] - camera.cy) / camera.fy,
            np.ones(4),
        ],
        axis=1,
    )
    p = d * (glass_distance_m * n[2] / (d @ n))[:, None]
    gx, gy = p @ e_x, (p - np.array([0, 0, glass_distance_m])) @ e_y
    return float(gx.min()), float(gx.max()), float(gy.min()), float(gy.max())


def row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per row, the dot product of the N x 3 arrays ``a`` and ``b`` (``b`` may be broadcast):
    (a0 b0 + a1 b1) + a2 b2, bit for bit ``np.sum(a * b, axis=1)`` (numpy sums 3 elements in
    that order) and ``np.linalg.norm(a, axis=1) ** 2`` for ``b = a``, at a third of their time
    (column products instead of a reduction over the short axis)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _refract(d: np.ndarray, normal: np.ndarray, eta: float) -> tuple[np.ndarray, np.ndarray]:
    """Snell refraction of unit rays ``d`` (N x 3) at unit normals pointing along the ray.

    Returns the refracted directions and a mask of total internal reflection.
    """
    cos_i = row_dot(d, normal)[:, None]
    k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    tir = k[:, 0] < 0
    t = eta * d + (np.sqrt(np.maximum(k, 0.0)) - eta * cos_i) * normal
    return t, tir


def _fresnel_t(cos_i: np.ndarray, n1: float, n2: float) -> np.ndarray:
    """Unpolarised Fresnel power transmittance for incidence cosines ``cos_i``."""
    cos_i = np.clip(cos_i, 0.0, 1.0)
    sin_t2 = (n1 / n2) ** 2 * (1.0 - cos_i * cos_i)
    cos_t = np.sqrt(np.maximum(1.0 - sin_t2, 0.0))
    rs = ((n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t + 1e-12)) ** 2
    rp = ((n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i + 1e-12)) ** 2
    return np.where(sin_t2 >= 1.0, 0.0, 1.0 - 0.5 * (rs + rp))


def trace_drops(
    camera: Camera,
    geometry: DropGeometry,
    glass_distance_m: float,
    background_m: float,
    tilt_deg: float = 0.0,
    rim_width: float = 0.12,
    rim_darkening: float = 0.5,
) -> DropLayer:
    """Ray-trace every pixel covered by a drop; see the module docstring for the optics.

    ``rim_width`` is the meniscus band as a fraction of the footprint radius and
    ``rim_darkening`` the fraction of light it loses at the contact line.
    """
    h, w = camera.height, camera.width
    n, e_x, e_y = _plane(glass_distance_m, tilt_deg)
    origin = np.array([0.0, 0.0, glass_distance_m])
    centres = origin + geometry.x[:, None] * e_x + geometry.y[:, None] * e_y
    # Bounding box of each footprint in the image (project points on its rim).
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    rim = centres[:, None, :] + geometry.radius_m[:, None, None] * (
        np.cos(ang)[None, :, None] * e_x + np.sin(ang)[None, :, None] * e_y
    )
    ru = camera.fx * rim[..., 0] / rim[..., 2] + camera.cx
    rv = camera.fy * rim[..., 1] / rim[..., 2] + camera.cy
    u0 = np.clip(np.floor(ru.min(1)).astype(int) - 1, 0, w)
    u1 = np.clip(np.ceil(ru.max(1)).astype(int) + 2, 0, w)
    v0 = np.clip(np.floor(rv.min(1)).astype(int) - 1, 0, h)
    v1 = np.clip(np.ceil(rv.max(1)).astype(int) + 2, 0, h)
    bw, bh = np.maximum(u1 - u0, 0), np.maximum(v1 - v0, 0)
    area = bw * bh
    drop = np.repeat(np.arange(len(geometry)), area)
    local = np.arange(drop.size) - np.repeat(np.cumsum(area) - area, area)
    pu = (u0[drop] + local % np.maximum(bw[drop], 1)).astype(np.float64)
    pv = (v0[drop] + local // np.maximum(bw[drop], 1)).astype(np.float64)

    d = np.stack([(pu - camera.cx) / camera.fx, (pv - camera.cy) / camera.fy, np.ones_like(pu)], 1)
    d /= np.sqrt(row_dot(d, d))[:, None]
    p = d * ((origin @ n) / (d @ n))[:, None]
    rel = p - centres[drop]
    rho = np.sqrt(row_dot(rel, rel)) / geometry.radius_m[drop]
    inside = rho < 1.0
    drop, pu, pv, d, p, rho = (
        drop[inside],
        pu[inside],
        pv[inside],
        d[inside],
        p[inside],
        rho[inside],
    )
    # Where footprints overlap, the drop listed last covers the pixel.
    flat = pv.astype(np.int64) * w + pu.astype(np.int64)
    order = np.lexsort((drop, flat))
    last = np.ones(order.size, bool)
    last[:-1] = flat[order][1:] != flat[order][:-1]
    sel = order[last]
    drop, pu, pv, d, p, rho, flat = drop[sel], pu[sel], pv[sel], d[sel], p[sel], rho[sel], flat[sel]

    tau = geometry.contact_angle_rad[drop]
    radius = geometry.radius_m[drop] / np.sin(tau)
    sphere_c = centres[drop] - (radius * np.cos(tau))[:, None] * n
    nn = np.broadcast_to(n, d.shape)
    d_w, _ = _refract(d, nn, 1.0 / N_WATER)
    t_in = _fresnel_t(d @ n, 1.0, N_WATER)
    oc = p - sphere_c
    b = row_dot(d_w, oc)
    c = row_dot(oc, oc) - radius * radius
    s = -b + np.sqrt(np.maximum(b * b - c, 0.0))
    q = p + s[:, None] * d_w
    m = (q - sphere_c) / radius[:, None]
    cos_out = row_dot(d_w, m)
    d_a, tir = _refract(d_w, m, N_WATER)
    t_out = _fresnel_t(cos_out, N_WATER, 1.0)
    reach = (background_m - q[:, 2]) / np.where(d_a[:, 2] > 1e-6, d_a[:, 2], np.nan)
    hit = q + reach[:, None] * d_a
    lost = tir | ~np.isfinite(reach) | (reach <= 0)
    hz = np.where(lost, 1.0, hit[:, 2])
    mx = np.where(lost, pu, camera.fx * hit[:, 0] / hz + camera.cx)
    my = np.where(lost, pv, camera.fy * hit[:, 1] / hz + camera.cy)
    meniscus = np.clip((rho - (1.0 - rim_width)) / rim_width, 0.0, 1.0)
    shade = t_in * t_out * (1.0 - rim_darkening * meniscus**2)
    shade = np.where(lost, 0.0, shade)

    map_x = np.tile(np.arange(w, dtype=np.float32), (h, 1))
    map_y = np.tile(np.arange(h, dtype=np.float32)[:, None], (1, w))
    map_x.reshape(-1)[flat] = mx
    map_y.reshape(-1)[flat] = my
    shade_img = np.ones(h * w, np.float32)
    shade_img[flat] = shade
    mask: np.ndarray = np.zeros(h * w, np.float32)
    mask[flat] = 1.0
    sigma = defocus_sigma_px(camera, glass_distance_m)
    mask = mask.reshape(h, w)
    return DropLayer(map_x, map_y, shade_img.reshape(h, w), mask, sigma, flat)


def defocus_sigma_px(camera: Camera, glass_distance_m: float) -> float:
    """The drop layer's blur (pixels): sigma = c / 4, c the thin-lens circle of confusion
    (diameter, pixels) of ``camera``'s lens at the glass, ``glass_distance_m`` metres away. A
    uniform disc of diameter c has per-axis standard deviation c / 4."""
    return float(camera.circle_of_confusion_px(glass_distance_m)) / 4.0


def refocus(layer: DropLayer, camera: Camera, glass_distance_m: float) -> DropLayer:
    """``layer`` as ``camera``'s lens sees it: the same trace (it depends on the intrinsics
    only), the defocus of that lens at the glass."""
    sigma = defocus_sigma_px(camera, glass_distance_m)
    if sigma == layer.blur_sigma_px:
        return layer
    return replace(layer, blur_sigma_px=sigma)


def defocus_regions(
    mask: np.ndarray, covered: np.ndarray, sigma: float
) -> tuple[DefocusRegion, ...]:
    """The boxes the drop layer ``mask`` (H x W, 1 at the flat indices ``covered``) defocused
    by ``sigma`` px is confined to, each with 1 - the defocused mask over it: the values the
    defocus of the whole mask has there. At half resolution (sigma >= 3) on a frame with an
    odd side the downsampling's weights are not 2 x 2 ones: one box, the whole frame."""
    h, w = mask.shape
    if sigma >= 3.0 and (h % 2 or w % 2):
        boxes = [(0, h, 0, w)] if covered.size else []
    else:
        boxes = support_boxes(covered, (h, w), blur_reach_px(sigma), crowded=1.0)
    if sum((y1 - y0) * (x1 - x0) for y0, y1, x0, x1 in boxes) > WHOLE_FRAME_SHARE * h * w:
        boxes = [(0, h, 0, w)]  # as fast as the boxes, without their per-box overhead
    if not boxes:
        return ()
    if len(boxes) == 1:
        order, ends = np.arange(covered.size), np.array([covered.size])
    else:
        # which box each pixel is in (they are disjoint); a 16-bit id sorts by radix, ~4x faster
        box_of = np.zeros((h, w), np.int16 if len(boxes) < 2**15 else np.int32)
        for k, (y0, y1, x0, x1) in enumerate(boxes):
            box_of[y0:y1, x0:x1] = k
        which = box_of.reshape(-1)[covered]
        order = np.argsort(which, kind="stable")
        ends = np.cumsum(np.bincount(which, minlength=len(boxes)))
    rows, cols = covered // w, covered % w
    out = []
    starts = ends - np.diff(ends, prepend=0)
    for (y0, y1, x0, x1), start, end in zip(boxes, starts, ends, strict=True):
        members = order[start:end]
        local = (rows[members] - y0) * (x1 - x0) + cols[members] - x0
        crop = mask[y0:y1, x0:x1]
        blurred = _defocus(crop, sigma)
        keep = 1.0 - crop if blurred is crop else np.subtract(1.0, blurred, out=blurred)
        out.append(DefocusRegion((y0, y1, x0, x1), members, local, expand3(keep)))
    return tuple(out)


def _defocus(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian defocus; large blurs are computed at half resolution (same result to ~1 %)."""
    if sigma < 0.3:
        return x
    if sigma < 3.0:
        return cv2.GaussianBlur(x, (0, 0), sigma)
    h, w = x.shape[:2]
    small = cv2.resize(x, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma / 2.0)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


@keeps_dtype
def apply_drops(image: np.ndarray, layer: DropLayer, in_place: bool = False) -> np.ndarray:
    """Composite a traced drop layer over ``image`` (H x W x 3, uint8 or float [0, 1]).

    out = I (1 - blur(m)) + blur(m * shade * I(refracted)): the glass layer is out of focus,
    the scene behind it is not. Only covered and blurred-over pixels are touched: the blurs run
    over the layer's regions (:func:`defocus_regions`) only. ``in_place``: write into a float32
    ``image`` the caller no longer needs (no copy of the frame outside the boxes; the refracted
    pixels are gathered before any box is written, and the boxes are disjoint).
    """
    if layer.covered.size == 0:
        return image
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
    light = seen * layer.shade.reshape(-1, 1)[layer.covered]
    h, w = layer.mask.shape
    whole = [r.box for r in layer.regions] == [(0, h, 0, w)]
    if in_place and image.dtype == np.float32 and image.flags.c_contiguous:
        out = image
    else:  # the image outside the boxes
        out = np.empty_like(image) if whole else image.copy()
    for r in layer.regions:
        y0, y1, x0, x1 = r.box
        content = np.zeros(((y1 - y0) * (x1 - x0), 3), np.float32)
        content[r.local] = light[r.members]
        c_b = _defocus(content.reshape(y1 - y0, x1 - x0, 3), layer.blur_sigma_px)
        box = out[y0:y1, x0:x1]  # a view: OpenCV writes into it
        cv2.add(cv2.multiply(image[y0:y1, x0:x1], r.keep3, dst=box), c_b, dst=box)
    return out


def lens_drops(
    image: np.ndarray,
    camera: Camera,
    rng: np.random.Generator,
    n_drops: int = 60,
    glass_distance_m: float = 0.25,
    background_m: float = 6.0,
    radius_mm: tuple[float, float] = (1.5, 4.0),
    contact_angle_deg: tuple[float, float] = (30.0, 45.0),
    tilt_deg: float = 0.0,
) -> np.ndarray:
    """Place ``n_drops`` drops on glass ``glass_distance_m`` metres from the lens and render them.

    Footprint radii in mm, contact angles in degrees, background plane at ``background_m``.

    >>> cam = Camera(fx=500.0, fy=500.0, cx=127.5, cy=63.5, width=256, height=128)
    >>> scene = np.full((128, 256, 3), 60, np.uint8)
    >>> scene[:40] = 200  # bright sky over a dark road
    >>> wet = lens_drops(scene, cam, np.random.default_rng(1), n_drops=5)
    >>> round(float((wet != scene).any(axis=2).mean()), 3)  # 5 drops of 1.5-4 mm at 0.25 m
    0.022
    """
    geometry = sample_geometry(
        camera, rng, n_drops, glass_distance_m, radius_mm, contact_angle_deg, tilt_deg
    )
    layer = trace_drops(camera, geometry, glass_distance_m, background_m, tilt_deg)
    return apply_drops(image, layer)

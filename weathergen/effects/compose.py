"""The physical order of the effects and the per-frame work they share.

Light from the scene is attenuated and scattered by haze and by the rain's own extinction on its
way to the camera (one transmission exp(-(beta + beta_rain) l), same atmospheric light), rain
streaks in the air are composited over that, and the drops on the glass in front of the lens
refract the result. The paper's protocol renders 2 rain draws x 1 drop layer x 2 haze draws.

:class:`FrameRenderer` holds what the variants of one frame share (float image, ray distance,
the guided filter's guide statistics, the traced drop layers) so each is computed once. Each
variant is seen through its own lens (``VariantParams.optics``: f-number and focus): the frame
camera with those optics blurs its streaks and defocuses its drops; a drop layer is traced once
and refocused per lens.
"""

from __future__ import annotations

import cv2
import numpy as np

from weathergen.camera import Camera
from weathergen.effects.drops import (
    DropGeometry,
    DropLayer,
    apply_drops,
    refocus,
    sample_geometry,
    trace_drops,
)
from weathergen.effects.haze import GuidedFilter, estimate_airlight, haze, rain_extinction
from weathergen.effects.params import OpticsParams, VariantParams
from weathergen.effects.rain import composite_streaks, splat_streaks, streak_samples
from weathergen.effects.util import exp_in_place, expand3, to_float, to_uint8

REFERENCE_BETA = 0.015  # 1/m, the middle of the default extinction range


def refined_distance(clean: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
    """Ray distance (m) whose transmission is edge-aware, computed once for every haze draw.

    Foggy Cityscapes refines t = exp(-beta l) with a guided filter guided by the clean image
    (window 41, eps 1e-3). Here that refinement is done once per frame, on the transmission at a
    reference beta, and mapped back to a distance: l' = -ln(GF(exp(-beta_ref l))) / beta_ref.
    Every draw then uses t = exp(-beta l') exactly, which equals the refined reference
    transmission raised to beta / beta_ref. Where the refined transmission vanishes (sky) l' is
    +inf.
    """
    t_ref = exp_in_place(np.multiply(distance_m, np.float32(-REFERENCE_BETA), dtype=np.float32))
    t_ref = GuidedFilter(clean, radius=20, eps=1e-3)(t_ref)
    out = cv2.log(np.clip(t_ref, 0.0, 1.0))  # ln 0 = -inf (the sky); OpenCV's vectorised log
    out /= np.float32(-REFERENCE_BETA)
    out[t_ref < 1e-6] = np.inf
    return out.astype(np.float32)


class FrameRenderer:
    """Render variants of one clean frame (uint8 RGB) with dense z-depth ``depth_m`` (metres).

    ``refine_haze`` enables the edge-aware (guided filter) transmission, see
    :func:`refined_distance`.
    """

    def __init__(
        self, clean: np.ndarray, depth_m: np.ndarray, camera: Camera, refine_haze: bool = True
    ):
        if clean.shape[:2] != (camera.height, camera.width):
            raise ValueError(f"image {clean.shape[:2]} does not match camera {camera.size[::-1]}")
        self.clean = clean
        self.camera = camera
        self.image = to_float(clean)
        self.distance = camera.ray_distance(depth_m)
        self.haze_distance = (
            refined_distance(clean, self.distance) if refine_haze else self.distance
        )
        self.sky_airlight = estimate_airlight(self.image, self.distance)
        self.sky3 = np.isposinf(self.distance)[..., None]
        self._layers: dict = {}
        self._focused: dict = {}
        self._rain: dict = {}
        self._streaks: dict = {}

    def camera_for(self, optics: OpticsParams | None) -> Camera:
        """The frame camera with the lens ``optics`` (None: the camera as given)."""
        if optics is None:
            return self.camera
        return self.camera.with_optics(optics.f_number, optics.focus_m)

    def _seen(self, key, layer: DropLayer, p, optics: OpticsParams | None) -> DropLayer:
        """``layer`` (traced with the frame camera, cached under ``key``) through ``optics``."""
        if optics is None:
            return layer
        k = (key, optics)
        if k not in self._focused:
            self._focused[k] = refocus(layer, self.camera_for(optics), p.glass_distance_m)
        return self._focused[k]

    def drop_layer(self, p, optics: OpticsParams | None = None) -> DropLayer:
        """The traced drop layer for drop parameters ``p`` seen through ``optics`` (cached)."""
        if p not in self._layers:
            rng = np.random.default_rng(p.seed)
            geom = sample_geometry(
                self.camera,
                rng,
                p.n_drops,
                p.glass_distance_m,
                p.radius_mm,
                p.contact_angle_deg,
                p.tilt_deg,
            )
            self._layers[p] = trace_drops(
                self.camera, geom, p.glass_distance_m, p.background_m, p.tilt_deg
            )
        return self._seen(p, self._layers[p], p, optics)

    def traced(self, p, geometry: DropGeometry, optics: OpticsParams | None = None) -> DropLayer:
        """The traced layer of an explicit drop ``geometry`` (a sequence's drop state) on the
        glass of drop parameters ``p``, seen through ``optics`` (cached: variants sharing a
        state trace it once)."""
        key = (p, *(a.tobytes() for a in (geometry.x, geometry.y, geometry.radius_m)))
        key += (geometry.contact_angle_rad.tobytes(),)
        if key not in self._layers:
            self._layers[key] = trace_drops(
                self.camera, geometry, p.glass_distance_m, p.background_m, p.tilt_deg
            )
        return self._seen(key, self._layers[key], p, optics)

    def rain(self, p, optics: OpticsParams | None = None) -> tuple[np.ndarray, int]:
        """Streak opacity (H x W x 3) and visible streak count for rain parameters ``p`` seen
        through ``optics`` (its circle of confusion blurs the streaks).

        The layer depends on the camera, its lens, the depth and the rain draw only, not on the
        haze, so variants that share a rain draw and a lens share it (cached); the streaks
        before their blur do not depend on the lens, so variants sharing a draw share those.
        """
        key = (p, optics)
        if key not in self._rain:
            if p not in self._streaks:  # the drops and their paths: the same through any lens
                self._streaks[p] = streak_samples(
                    self.camera,
                    self.distance,
                    p.rate_mm_h,
                    p.angle_deg,
                    np.random.default_rng(p.seed),
                    exposure_s=p.exposure_s,
                )
            samples = self._streaks[p]
            alpha = splat_streaks(
                samples,
                self.camera_for(optics),
            )
            self._rain[key] = (expand3(alpha), samples.stats.get("n_visible_streaks", 0))
        return self._rain[key]

    def veiled(self, vp: VariantParams) -> tuple[np.ndarray, np.ndarray]:
        """The frame after haze and the rain's extinction (float32 RGB) and the airlight used.

        The atmospheric light is the haze draw's A, or without haze the frame's own sky
        (:func:`~weathergen.effects.haze.estimate_airlight`); it is also the sky radiance that
        rain drops refract. Under the rain's veil alone the sky keeps its own radiance: the
        airlight along a sky ray is what that ray shows (A(x) = J(x), so I = J there), which keeps
        a real sky's clouds instead of flattening them to their mean. A haze draw's A replaces
        the sky, as in Foggy Cityscapes (a fog sky is flat).
        """
        beta_rain = rain_extinction(vp.rain.rate_mm_h) if vp.rain is not None else 0.0
        airlight = np.asarray(
            vp.haze.airlight if vp.haze is not None else self.sky_airlight, np.float32
        )
        beta = (vp.haze.beta if vp.haze is not None else 0.0) + beta_rain
        if beta <= 0:
            return self.image, airlight
        img = haze(self.image, self.haze_distance, beta, airlight)
        if vp.haze is None:
            np.copyto(img, self.image, where=self.sky3)
        return img, airlight

    def streak_delta_dn(self, vp: VariantParams) -> np.ndarray:
        """How much the rain streaks alone change each pixel (H x W, 8-bit DN, max over RGB)."""
        if vp.rain is None:
            return np.zeros((self.camera.height, self.camera.width), np.float32)
        img, airlight = self.veiled(vp)
        streaked = composite_streaks(img, self.rain(vp.rain, vp.optics)[0], airlight)
        return np.abs(streaked - img).max(axis=2) * np.float32(255.0)

    def render(
        self, vp: VariantParams, drops: DropGeometry | None = None
    ) -> tuple[np.ndarray, dict]:
        """Render one variant through its lens (``vp.optics``); returns uint8 RGB and statistics
        (``n_streaks``). ``drops``: the
        drop geometry to render on ``vp.drops``' glass instead of the one its seed draws (the
        state of a sequence, :mod:`weathergen.sequences`)."""
        img, airlight = self.veiled(vp)
        stats = {"n_streaks": 0}
        if vp.rain is not None:
            alpha3, stats["n_streaks"] = self.rain(vp.rain, vp.optics)
            img = composite_streaks(img, alpha3, airlight)
        own = img is not self.image  # this variant's own buffer: the steps below may overwrite it
        layer = None
        if vp.drops is not None and drops is not None:
            if len(drops):
                layer = self.traced(vp.drops, drops, vp.optics)
        elif vp.drops is not None and vp.drops.n_drops > 0:
            layer = self.drop_layer(vp.drops, vp.optics)
        if layer is not None:
            img = apply_drops(img, layer, in_place=own)
            own = own or img is not self.image
        return to_uint8(img, in_place=own), stats


def render_variant(
    clean: np.ndarray, depth_m: np.ndarray, camera: Camera, vp: VariantParams
) -> np.ndarray:
    """Render a single variant from its parameters (uint8 RGB)."""
    return FrameRenderer(clean, depth_m, camera).render(vp)[0]

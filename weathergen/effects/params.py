"""What one degraded variant is rendered from: one frozen dataclass per effect, and the lens.

:mod:`weathergen.sampling` draws these and :mod:`weathergen.effects.compose` renders them; they
live here, below both, so that the renderer does not import the sampler that imports the
physics. ``from weathergen.sampling import VariantParams`` keeps working.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class HazeParams:
    """Extinction ``beta`` (1/m) and atmospheric light (RGB, fraction of full scale)."""

    beta: float
    airlight: tuple[float, float, float]


@dataclass(frozen=True)
class RainParams:
    """Rain ``rate_mm_h`` (mm/h) falling ``angle_deg`` from vertical during ``exposure_s``;
    ``seed`` fixes the drop population; ``preset`` is 'light' or 'heavy'."""

    preset: str
    rate_mm_h: float
    angle_deg: float
    exposure_s: float
    seed: int


@dataclass(frozen=True)
class DropParams:
    """A lens-drop layer: count, glass and background distances (m), tilt (degrees), the
    footprint radius (mm) and contact angle (degrees) ranges and the geometry ``seed``."""

    n_drops: int
    glass_distance_m: float
    background_m: float
    tilt_deg: float
    radius_mm: tuple[float, float]
    contact_angle_deg: tuple[float, float]
    seed: int


@dataclass(frozen=True)
class OpticsParams:
    """The lens of the camera that sees the weather: f-number ``f_number`` and the distance
    ``focus_m`` (metres) it is focused at. The drops' defocus and the streaks' blur follow it
    (:meth:`weathergen.camera.Camera.circle_of_confusion_px`); the intrinsics stay the frame's."""

    f_number: float
    focus_m: float


@dataclass(frozen=True)
class VariantParams:
    """Everything needed to render one degraded variant of a frame. ``optics``: the lens it is
    seen through; None = the frame camera's own (f/6 focused at 6 m unless it says otherwise:
    rows of shards written before the optics were sampled)."""

    variant: int
    seed: int
    haze_draw: int
    rain_draw: int
    haze: HazeParams | None
    rain: RainParams | None
    drops: DropParams | None
    optics: OpticsParams | None = None

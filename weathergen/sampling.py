"""Parameter ranges, per-sample seeds and draws: one dataclass per effect.

Sampling is separate from rendering: :func:`sample_variants` turns a frame seed into the
parameters of every degraded variant of that frame, and :mod:`weathergen.effects.compose`
renders a variant from its parameters alone. A parameter row stored in a shard
(:data:`PARAMS_DTYPE`) converts back with :func:`from_row`, so any sample can be regenerated
bit for bit from the clean frame, its depth and its row.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from weathergen.effects.haze import visibility_m

PROTOCOLS = ("paper", "all", "haze", "rain", "drops")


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
class VariantParams:
    """Everything needed to render one degraded variant of a frame."""

    variant: int
    seed: int
    haze_draw: int
    rain_draw: int
    haze: HazeParams | None
    rain: RainParams | None
    drops: DropParams | None


@dataclass(frozen=True)
class SamplingConfig:
    """Parameter ranges (uniform draws) and the protocol.

    protocol 'paper': 2 rain draws (light, heavy) x 1 drop layer x 2 haze draws = 4 variants,
    all three effects at once. 'all': ``n_variants`` variants with all effects, each with its
    own draws (rain preset alternating light/heavy). 'haze', 'rain', 'drops': that effect only,
    ``n_variants`` variants.
    """

    protocol: str = "paper"
    n_variants: int = 4
    beta_per_m: tuple[float, float] = (0.005, 0.03)
    airlight: tuple[float, float] = (0.7, 1.0)
    airlight_tint: float = 0.04
    light_rain_mm_h: tuple[float, float] = (5.0, 15.0)
    heavy_rain_mm_h: tuple[float, float] = (50.0, 100.0)
    rain_angle_deg: tuple[float, float] = (-30.0, 30.0)
    exposure_s: tuple[float, float] = (0.002, 0.008)
    n_drops: tuple[int, int] = (30, 120)
    glass_distance_m: tuple[float, float] = (0.15, 0.4)
    background_m: tuple[float, float] = (4.0, 8.0)
    drop_radius_mm: tuple[float, float] = (1.5, 4.0)
    contact_angle_deg: tuple[float, float] = (30.0, 45.0)
    tilt_deg: float = 0.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if self.protocol != "paper" and self.n_variants < 1:
            raise ValueError("n_variants must be at least 1")
        for name in ("beta_per_m", "airlight", "light_rain_mm_h", "heavy_rain_mm_h", "n_drops"):
            lo, hi = getattr(self, name)
            if lo > hi or lo < 0:
                raise ValueError(f"{name}: need 0 <= low <= high, got {lo}, {hi}")

    @property
    def variants_per_frame(self) -> int:
        return 4 if self.protocol == "paper" else self.n_variants

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> SamplingConfig:
        d = json.loads(text)
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**fields)


def frame_seed(seed: int, split: str, index: int) -> int:
    """The 63-bit seed of frame ``index`` of ``split`` for the run seed ``seed``."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(split.encode()), int(index)])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def _child_seeds(seed: int, n: int) -> list[int]:
    return [
        int(c.generate_state(1, np.uint64)[0] >> np.uint64(1))
        for c in np.random.SeedSequence(seed).spawn(n)
    ]


def _haze(rng: np.random.Generator, cfg: SamplingConfig) -> HazeParams:
    beta = float(rng.uniform(*cfg.beta_per_m))
    a = float(rng.uniform(*cfg.airlight))
    tint = float(rng.uniform(-cfg.airlight_tint, cfg.airlight_tint))
    r, g, b = (float(np.clip(a + tint * s, 0.0, 1.0)) for s in (-0.5, 0.0, 0.5))
    return HazeParams(beta=beta, airlight=(r, g, b))


def _rain(rng: np.random.Generator, cfg: SamplingConfig, preset: str, seed: int) -> RainParams:
    rate = cfg.light_rain_mm_h if preset == "light" else cfg.heavy_rain_mm_h
    return RainParams(
        preset=preset,
        rate_mm_h=float(rng.uniform(*rate)),
        angle_deg=float(rng.uniform(*cfg.rain_angle_deg)),
        exposure_s=float(rng.uniform(*cfg.exposure_s)),
        seed=seed,
    )


def _drops(rng: np.random.Generator, cfg: SamplingConfig, seed: int) -> DropParams:
    return DropParams(
        n_drops=int(rng.integers(cfg.n_drops[0], cfg.n_drops[1] + 1)),
        glass_distance_m=float(rng.uniform(*cfg.glass_distance_m)),
        background_m=float(rng.uniform(*cfg.background_m)),
        tilt_deg=float(cfg.tilt_deg),
        radius_mm=(float(cfg.drop_radius_mm[0]), float(cfg.drop_radius_mm[1])),
        contact_angle_deg=(float(cfg.contact_angle_deg[0]), float(cfg.contact_angle_deg[1])),
        seed=seed,
    )


def sample_variants(cfg: SamplingConfig, seed: int) -> list[VariantParams]:
    """Draw the parameters of every variant of one frame from its frame ``seed``."""
    rng = np.random.default_rng(seed)
    n = cfg.variants_per_frame
    seeds = _child_seeds(seed, 2 * n + 1)
    if cfg.protocol == "paper":
        hazes = [_haze(rng, cfg) for _ in range(2)]
        rains = [_rain(rng, cfg, p, s) for p, s in zip(("light", "heavy"), seeds[:2], strict=True)]
        shared_drops = _drops(rng, cfg, seeds[2])
        return [
            VariantParams(2 * r + h, seed, h, r, hazes[h], rains[r], shared_drops)
            for r in range(2)
            for h in range(2)
        ]
    out = []
    for v in range(n):
        use = cfg.protocol
        haze = _haze(rng, cfg) if use in ("all", "haze") else None
        preset = "light" if v % 2 == 0 else "heavy"
        rain = _rain(rng, cfg, preset, seeds[2 * v]) if use in ("all", "rain") else None
        drops = _drops(rng, cfg, seeds[2 * v + 1]) if use in ("all", "drops") else None
        out.append(VariantParams(v, seed, v, v, haze, rain, drops))
    return out


PARAMS_DTYPE = np.dtype(
    [
        ("variant", "<i4"),
        ("clean_index", "<i8"),
        ("seed", "<u8"),
        ("haze_draw", "<i4"),
        ("rain_draw", "<i4"),
        ("beta", "<f8"),
        ("mor_m", "<f8"),
        ("airlight", "<f8"),
        ("airlight_r", "<f8"),
        ("airlight_g", "<f8"),
        ("airlight_b", "<f8"),
        ("rain_preset", "S5"),
        ("rain_rate_mm_h", "<f8"),
        ("rain_angle_deg", "<f8"),
        ("rain_exposure_s", "<f8"),
        ("rain_seed", "<u8"),
        ("n_streaks", "<i8"),
        ("n_drops", "<i4"),
        ("glass_distance_m", "<f8"),
        ("background_m", "<f8"),
        ("tilt_deg", "<f8"),
        ("drop_radius_min_mm", "<f8"),
        ("drop_radius_max_mm", "<f8"),
        ("contact_angle_min_deg", "<f8"),
        ("contact_angle_max_deg", "<f8"),
        ("drops_seed", "<u8"),
    ]
)


def to_row(vp: VariantParams, clean_index: int, n_streaks: int = 0) -> np.ndarray:
    """One structured row (:data:`PARAMS_DTYPE`) for a variant; absent effects are zeros/NaN."""
    row = np.zeros((), PARAMS_DTYPE)
    row["variant"], row["clean_index"], row["seed"] = vp.variant, clean_index, vp.seed
    row["haze_draw"], row["rain_draw"] = vp.haze_draw, vp.rain_draw
    nan = float("nan")
    if vp.haze is not None:
        row["beta"], row["mor_m"] = vp.haze.beta, visibility_m(vp.haze.beta)
        row["airlight"] = float(np.mean(vp.haze.airlight))
        row["airlight_r"], row["airlight_g"], row["airlight_b"] = vp.haze.airlight
    else:
        row["mor_m"] = float("inf")
        for k in ("airlight", "airlight_r", "airlight_g", "airlight_b"):
            row[k] = nan
    if vp.rain is not None:
        row["rain_preset"] = vp.rain.preset.encode()
        row["rain_rate_mm_h"], row["rain_angle_deg"] = vp.rain.rate_mm_h, vp.rain.angle_deg
        row["rain_exposure_s"], row["rain_seed"] = vp.rain.exposure_s, vp.rain.seed
        row["n_streaks"] = n_streaks
    if vp.drops is not None:
        d = vp.drops
        row["n_drops"], row["glass_distance_m"] = d.n_drops, d.glass_distance_m
        row["background_m"], row["tilt_deg"], row["drops_seed"] = d.background_m, d.tilt_deg, d.seed
        row["drop_radius_min_mm"], row["drop_radius_max_mm"] = d.radius_mm
        row["contact_angle_min_deg"], row["contact_angle_max_deg"] = d.contact_angle_deg
    return row


def from_row(row: np.void | np.ndarray) -> VariantParams:
    """Inverse of :func:`to_row`: the parameters to re-render a stored variant."""
    haze = None
    if row["beta"] > 0:
        haze = HazeParams(
            float(row["beta"]),
            (float(row["airlight_r"]), float(row["airlight_g"]), float(row["airlight_b"])),
        )
    rain = None
    if row["rain_rate_mm_h"] > 0:
        rain = RainParams(
            bytes(row["rain_preset"]).decode(),
            float(row["rain_rate_mm_h"]),
            float(row["rain_angle_deg"]),
            float(row["rain_exposure_s"]),
            int(row["rain_seed"]),
        )
    drops = None
    if row["n_drops"] > 0:
        drops = DropParams(
            int(row["n_drops"]),
            float(row["glass_distance_m"]),
            float(row["background_m"]),
            float(row["tilt_deg"]),
            (float(row["drop_radius_min_mm"]), float(row["drop_radius_max_mm"])),
            (float(row["contact_angle_min_deg"]), float(row["contact_angle_max_deg"])),
            int(row["drops_seed"]),
        )
    return VariantParams(
        int(row["variant"]),
        int(row["seed"]),
        int(row["haze_draw"]),
        int(row["rain_draw"]),
        haze,
        rain,
        drops,
    )

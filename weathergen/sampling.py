"""Parameter ranges, per-sample seeds and draws of the per-effect dataclasses of
:mod:`weathergen.effects.params` (importable from here too).

Sampling is separate from rendering: :func:`sample_variants` turns a frame seed into the
parameters of every degraded variant of that frame, and :mod:`weathergen.effects.compose`
renders a variant from its parameters alone. A parameter row stored in a shard
(:data:`PARAMS_DTYPE`) converts back with :func:`from_row`, so any sample can be regenerated
bit for bit from the clean frame, its depth and its row.

The camera that sees the weather is sampled too (:class:`OpticsParams`): a dash camera's fast
lens (f/1.6-f/2.8) focused near its hyperfocal distance, so that drops on the glass a few
decimetres away are strongly defocused. It is drawn from its own stream under the frame seed,
so the haze, rain and drop draws are those of a run without it; by default one lens per frame,
shared by its variants (``SamplingConfig.lens``).
"""

from __future__ import annotations

import json
import zlib
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from weathergen.camera import Camera
from weathergen.effects.haze import visibility_m
from weathergen.effects.params import (
    DropParams,
    HazeParams,
    OpticsParams,
    RainParams,
    VariantParams,
)

PROTOCOLS = ("paper", "all", "haze", "rain", "drops")
OPTICS = ("dashcam", "camera")
LENS_PER = ("frame", "variant")  # SamplingConfig.lens: one lens per frame, or one per variant
_OPTICS_STREAM = 0x0B71C5  # the optics' generator: SeedSequence([frame seed, this])


@dataclass(frozen=True)
class SamplingConfig:
    """Parameter ranges (uniform draws) and the protocol.

    protocol 'paper': 2 rain draws (light, heavy) x 1 drop layer x 2 haze draws = 4 variants,
    all three effects at once. 'all': ``n_variants`` variants with all effects, each with its
    own draws (rain preset alternating light/heavy). 'haze', 'rain', 'drops': that effect only,
    ``n_variants`` variants.

    ``optics`` 'dashcam': the lens is drawn as a dash camera's: f-number in
    ``f_number`` (log-uniform when ``f_number_log``, i.e. uniform in stops; else uniform),
    focused at the hyperfocal distance H = f^2 / (N c) + f for an acceptable circle of
    confusion c of ``coc_px`` pixel pitches of a ``sensor_px`` pixels wide dash-camera sensor
    with the frame's field of view (c = coc_px x sensor width / sensor_px, the sensor width
    being width x f / fx: the same at any rendered size), times a factor drawn log-uniformly in
    ``focus_jitter`` (the spread of a fixed-focus lens as set at the factory; (1, 1) = exactly
    H). 'camera': the frame camera's own optics (the old f/6 focused at 6 m).

    ``lens`` 'frame': one lens per frame, the first draw of the optics' stream, shared by all of
    the frame's variants (one dash camera takes the frame, whatever the weather: the paper's
    one drop layer per clean image looks the same in its 4 variants, as a sequence's one lens
    does in all its frames). 'variant': a lens drawn per variant, as runs made before this
    setting did (so their datasets regenerate bit for bit; their stored configuration has no
    ``lens``, which is how 'variant' is stored).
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
    optics: str = "dashcam"
    lens: str = "frame"
    f_number: tuple[float, float] = (1.6, 2.8)
    f_number_log: bool = True
    coc_px: float = 2.0
    sensor_px: int = 1920
    focus_jitter: tuple[float, float] = (0.8, 1.25)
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
        if self.optics not in OPTICS:
            raise ValueError(f"optics must be one of {OPTICS}, got {self.optics!r}")
        if self.lens not in LENS_PER:
            raise ValueError(f"lens must be one of {LENS_PER}, got {self.lens!r}")
        for name in ("f_number", "focus_jitter"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name}: need 0 < low <= high, got {lo}, {hi}")
        if not self.coc_px > 0 or not self.sensor_px > 0:
            raise ValueError(
                f"coc_px and sensor_px must be > 0, got {self.coc_px}, {self.sensor_px}"
            )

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


def _uniform(rng: np.random.Generator, lo: float, hi: float, log: bool) -> float:
    if log:
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    return float(rng.uniform(lo, hi))


def acceptable_coc_m(cfg: SamplingConfig, camera: Camera) -> float:
    """The acceptable circle of confusion (metres on the sensor) the focus is set for:
    ``cfg.coc_px`` pitches of a ``cfg.sensor_px`` pixels wide sensor of ``camera``'s width."""
    return cfg.coc_px * camera.sensor_width_mm() * 1e-3 / cfg.sensor_px


def sample_optics(rng: np.random.Generator, cfg: SamplingConfig, camera: Camera) -> OpticsParams:
    """One lens for ``camera`` under ``cfg`` (see :class:`SamplingConfig`): the f-number, then
    the focus as a jittered hyperfocal distance at that f-number."""
    if cfg.optics == "camera":
        return OpticsParams(float(camera.f_number), float(camera.focus_m))
    n = _uniform(rng, *cfg.f_number, cfg.f_number_log)
    jitter = _uniform(rng, *cfg.focus_jitter, True)
    return OpticsParams(n, camera.hyperfocal_m(acceptable_coc_m(cfg, camera), n) * jitter)


def optics_rng(seed: int) -> np.random.Generator:
    """The generator the lenses of the variants drawn from ``seed`` come from (a stream of its
    own: the other draws do not depend on whether or how the optics are sampled)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), _OPTICS_STREAM]))


def sample_variants(cfg: SamplingConfig, seed: int, camera: Camera) -> list[VariantParams]:
    """Draw the parameters of every variant of one frame from its frame ``seed``; ``camera``
    (the frame's, at the rendered size) is what the lenses are drawn for: the hyperfocal
    distance depends on its focal length and pixel pitch."""
    rng = np.random.default_rng(seed)
    stream = optics_rng(seed)
    shared = sample_optics(stream, cfg, camera) if cfg.lens == "frame" else None

    def lens() -> OpticsParams:
        return shared if shared is not None else sample_optics(stream, cfg, camera)

    n = cfg.variants_per_frame
    seeds = _child_seeds(seed, 2 * n + 1)
    if cfg.protocol == "paper":
        hazes = [_haze(rng, cfg) for _ in range(2)]
        rains = [_rain(rng, cfg, p, s) for p, s in zip(("light", "heavy"), seeds[:2], strict=True)]
        shared_drops = _drops(rng, cfg, seeds[2])
        return [
            VariantParams(
                2 * r + h,
                seed,
                h,
                r,
                hazes[h],
                rains[r],
                shared_drops,
                lens(),
            )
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
        out.append(VariantParams(v, seed, v, v, haze, rain, drops, lens()))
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
        ("f_number", "<f8"),
        ("focus_m", "<f8"),
    ]
)
# The fields rows gained with the sampled optics (shard format 1.5); older rows lack them and
# replay with the frame camera's own lens (:func:`from_row`).
OPTICS_FIELDS = ("f_number", "focus_m")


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
    if vp.optics is not None:
        row["f_number"], row["focus_m"] = vp.optics.f_number, vp.optics.focus_m
    else:
        row["f_number"] = row["focus_m"] = nan
    return row


def from_row(row: np.void | np.ndarray) -> VariantParams:
    """Inverse of :func:`to_row`: the parameters to re-render a stored variant. A row without
    the optics fields (older shards) or with NaN there gives ``optics=None``: the camera's own."""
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
    optics = None
    names = row.dtype.names or ()
    if all(k in names for k in OPTICS_FIELDS) and np.isfinite(row["f_number"]):
        optics = OpticsParams(float(row["f_number"]), float(row["focus_m"]))
    return VariantParams(
        int(row["variant"]),
        int(row["seed"]),
        int(row["haze_draw"]),
        int(row["rain_draw"]),
        haze,
        rain,
        drops,
        optics,
    )


def upgrade_rows(rows: np.ndarray, camera: Camera) -> np.ndarray:
    """Rows of an older parameter table as :data:`PARAMS_DTYPE` rows: the fields they have
    copied, the optics that were not sampled then filled in with ``camera``'s own (the shard's
    camera: f/6 focused at 6 m), which is the lens they were rendered with."""
    rows = np.asarray(rows)
    if rows.dtype == PARAMS_DTYPE:
        return rows
    out = np.zeros(rows.shape, PARAMS_DTYPE)
    for name in rows.dtype.names or ():
        if name in (PARAMS_DTYPE.names or ()):
            out[name] = rows[name]
    have = rows.dtype.names or ()
    if "f_number" not in have:
        out["f_number"] = camera.f_number
    if "focus_m" not in have:
        out["focus_m"] = camera.focus_m
    return out

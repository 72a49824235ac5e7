"""Weather that stays coherent along a sequence (a drive, a clip, a video): sampling over time.

A sequence's weather is drawn once, from its sequence seed (:func:`sequence_seed`: the run seed
and the sequence id), with the same draws as one frame (:func:`~weathergen.sampling.
sample_variants`), one state per variant. It then evolves in physical time t = frame / fps:

- **haze:** beta and A stay fixed; with ``haze_drift_s`` = tau > 0, ln beta drifts as an
  Ornstein-Uhlenbeck process around the drawn value with correlation time tau seconds and
  stationary standard deviation ``haze_drift_sd``, sampled exactly at the frame times:
  x_{k+1} = mu + (x_k - mu) a + sd sqrt(1 - a^2) xi_k, a = exp(-dt / tau), xi_k ~ N(0, 1);
- **rain:** rate, drop-size distribution, fall angle and exposure stay fixed; the streaks are a
  new drop population every frame (the rain seed of frame k is derived from the sequence's);
- **lens drops:** the layer drawn at t = 0 evolves with :mod:`weathergen.effects.drop_dynamics`
  (impacts at the variant's rain rate, coalescence, sliding, the wiper), stepped at dt = 1 / fps
  from the sequence's first frame, with the generator of step k seeded by (the drop seed, the
  rain draw, k). The state of frame k is therefore a function of the sequence seed and k alone:
  a frame replayed on its own (:func:`replay`) is simulated from the start and renders bit for
  bit as it did in its sequence, whichever shard or worker rendered it;
- **the camera:** one lens (f-number and focus, :func:`~weathergen.sampling.sample_optics`)
  per sequence, drawn from the sequence seed and shared by all its variants and frames: one dash
  camera films the drive, whatever the weather.

Sampling stays separate from rendering: :class:`SequenceWeather` gives each frame's
:class:`~weathergen.sampling.VariantParams` plus its drop geometry; the renderer
(:class:`~weathergen.effects.compose.FrameRenderer`) draws them. A frame's parameters row keeps
the sequence's variant (the drop layer's initial draw, its seed), the frame's haze beta and rain
seed; the row of :data:`SEQUENCE_DTYPE` beside it holds the sequence seed, the frame number and
time and the dynamics' parameters, which is all :func:`replay` needs.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from dataclasses import asdict, dataclass, replace

import numpy as np

from weathergen.camera import Camera
from weathergen.datasets.base import SequenceRef
from weathergen.effects.drop_dynamics import (
    DropDynamics,
    DropState,
    Glass,
    critical_radius,
    initial_state,
    step,
)
from weathergen.effects.drops import DropGeometry, sample_geometry, visible_glass
from weathergen.effects.haze import visibility_m
from weathergen.sampling import (
    DropParams,
    SamplingConfig,
    VariantParams,
    optics_rng,
    sample_optics,
    sample_variants,
)

_HAZE, _RAIN, _DROPS, _IMPACT, _OPTICS = 1, 2, 3, 4, 5  # stream tags under a sequence seed
CHECKPOINT_EVERY = 32  # steps between the drop states a simulation keeps (fast replay)
MAX_CHECKPOINTS = 256  # beyond that the spacing doubles: memory stays flat over a long video


@dataclass(frozen=True)
class SequenceConfig:
    """How weather evolves along a sequence (stored in the run's configuration).

    ``fps``: frames per second where the dataset does not say (folder); ``haze_drift_s``: the
    correlation time (s) of the haze's drift, 0 = constant; ``haze_drift_sd``: its stationary
    standard deviation of ln beta; ``glass_exposure``, ``drop_min_mm``, ``hysteresis`` and
    ``wiper_period_s`` (0 = no wiper): :class:`~weathergen.effects.drop_dynamics.DropDynamics`."""

    haze_drift_s: float = 0.0
    haze_drift_sd: float = 0.3
    glass_exposure: float = 0.02
    drop_min_mm: float = 0.5
    hysteresis: float = 0.2
    wiper_period_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("haze_drift_s", "haze_drift_sd", "glass_exposure", "wiper_period_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


SEQUENCE_DTYPE = np.dtype(
    [
        ("sequence_seed", "<u8"),
        ("sequence_frame", "<i8"),
        ("time_s", "<f8"),
        ("fps", "<f8"),
        ("haze_beta0", "<f8"),
        ("haze_drift_s", "<f8"),
        ("haze_drift_sd", "<f8"),
        ("impact_rate_mm_h", "<f8"),
        ("glass_exposure", "<f8"),
        ("drop_min_mm", "<f8"),
        ("contact_angle_min_deg", "<f8"),
        ("contact_angle_max_deg", "<f8"),
        ("hysteresis", "<f8"),
        ("wiper_period_s", "<f8"),
        ("n_drops_now", "<i4"),
        ("impacts", "<i8"),
    ]
)
SEQUENCE_ID_BYTES = 128  # the fixed-width ASCII of a shard's ``sequence_id`` column


def _seed(*words: int) -> int:
    ss = np.random.SeedSequence([int(w) for w in words])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def sequence_seed(seed: int, sequence_id: str) -> int:
    """The 63-bit seed of sequence ``sequence_id`` under run seed ``seed`` (SHA-256 of the id,
    so any id of any length has its own seed)."""
    digest = hashlib.sha256(sequence_id.encode("utf-8", "surrogateescape")).digest()
    words = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4)]
    return _seed(seed, 0x5E9, *words)


def glass_of(camera: Camera, p: DropParams) -> Glass:
    """The visible glass of drop layer ``p`` seen by ``camera``."""
    x0, x1, y0, y1 = visible_glass(camera, p.glass_distance_m, p.tilt_deg)
    return Glass((x0, x1), (y0, y1), p.tilt_deg)


def initial_geometry(camera: Camera, p: DropParams, dyn: DropDynamics) -> DropGeometry:
    """The drop layer at t = 0: the layer one frame with ``p`` draws (same seed and place),
    its radii drawn up to the critical radius of the steepest contact angle, so that it starts
    settled (a drop above that would already have run off the glass)."""
    lo, hi = p.radius_mm
    glass = glass_of(camera, p)
    r_crit_mm = 1e3 * critical_radius(np.radians(p.contact_angle_deg[1]), dyn, glass)
    hi = max(lo, min(hi, 0.98 * r_crit_mm))
    return sample_geometry(
        camera,
        np.random.default_rng(p.seed),
        p.n_drops,
        p.glass_distance_m,
        (lo, hi),
        p.contact_angle_deg,
        p.tilt_deg,
    )


class DropRun:
    """One drop layer's simulation from its sequence's start, with a state kept every
    :data:`CHECKPOINT_EVERY` steps, so frames asked in any order cost at most that many steps
    beyond the furthest one reached (the spacing doubles whenever more than
    :data:`MAX_CHECKPOINTS` would be kept)."""

    def __init__(self, camera: Camera, p: DropParams, dyn: DropDynamics, dt: float, key: int):
        self.camera, self.p, self.dyn, self.dt, self.key = camera, p, dyn, float(dt), int(key)
        self.glass = glass_of(camera, p)
        self.checkpoints = {0: initial_state(initial_geometry(camera, p, dyn))}
        self.state = self.checkpoints[0]
        self.spacing = CHECKPOINT_EVERY

    def at(self, frame: int) -> DropState:
        """The state at frame ``frame`` (``frame`` steps of dt after the start)."""
        if frame < 0:
            raise ValueError(f"frame must be >= 0, got {frame}")
        if self.state.steps > frame:
            self.state = self.checkpoints[max(k for k in self.checkpoints if k <= frame)]
        state = self.state
        while state.steps < frame:
            rng = np.random.default_rng([self.p.seed, self.key, state.steps])
            state = step(state, self.dyn, self.glass, self.dt, rng)
            if state.steps % self.spacing == 0:
                self.checkpoints[state.steps] = state
                if len(self.checkpoints) > MAX_CHECKPOINTS:
                    self.spacing *= 2
                    self.checkpoints = {
                        k: s for k, s in self.checkpoints.items() if k % self.spacing == 0
                    }
        self.state = state
        return state


# Simulations kept per process, most recently used last (a shard holds frames of a few
# sequences; a shuffled split visits many).
_RUNS: OrderedDict = OrderedDict()
_RUNS_MAX = 128  # a shuffled KITTI split visits ~30 drives x 2 rain draws


def drop_run(camera: Camera, p: DropParams, dyn: DropDynamics, dt: float, key: int) -> DropRun:
    """The cached :class:`DropRun` of these arguments (a new one the first time)."""
    k = (camera.to_json(), p, dyn, float(dt), int(key))
    run = _RUNS.pop(k, None)
    if run is None:
        run = DropRun(camera, p, dyn, dt, key)
    _RUNS[k] = run
    while len(_RUNS) > _RUNS_MAX:
        _RUNS.popitem(last=False)
    return run


@dataclass(frozen=True)
class FrameWeather:
    """One variant of one frame of a sequence: its parameters, the drop geometry to render
    (None: no drops) and its :data:`SEQUENCE_DTYPE` row."""

    params: VariantParams
    drops: DropGeometry | None
    row: np.ndarray


def _ou_beta(beta0: float, seed: int, frame: int, dt: float, tau: float, sd: float) -> float:
    """ln beta of the Ornstein-Uhlenbeck drift at ``frame``, started at ln beta0."""
    if tau <= 0 or sd <= 0 or frame == 0:
        return beta0
    mu = np.log(beta0)
    a = np.exp(-dt / tau)
    xi = np.random.default_rng(seed).standard_normal(frame)
    x = mu
    noise = sd * np.sqrt(1.0 - a * a)
    for k in range(frame):
        x = mu + (x - mu) * a + noise * xi[k]
    return float(np.exp(x))


class SequenceWeather:
    """The weather of one sequence (``seq_seed``) under ``sampling`` and ``cfg``, for
    ``camera``; :meth:`frame` gives every variant's :class:`FrameWeather` at a frame. Drawn
    (``base`` None), every variant is seen through the sequence's one lens; ``base`` variants
    given explicitly keep the optics they carry."""

    def __init__(
        self,
        sampling: SamplingConfig,
        cfg: SequenceConfig,
        seq_seed: int,
        camera: Camera,
        fps: float,
        base: list[VariantParams] | None = None,
    ):
        self.sampling, self.cfg, self.seed, self.camera = sampling, cfg, int(seq_seed), camera
        self.fps = float(fps)
        self.explicit = base is not None
        if base is None:
            lens = sample_optics(optics_rng(_seed(self.seed, _OPTICS)), sampling, camera)
            base = [replace(vp, optics=lens) for vp in sample_variants(sampling, self.seed, camera)]
        self.base = base

    def impact_rate_mm_h(self, vp: VariantParams) -> float:
        """The rain rate that puts drops on the glass: the variant's, or without rain in the
        variant (protocol 'drops') a light-rain rate drawn from the sequence seed (none for
        ``base`` variants given explicitly: drops without rain only persist)."""
        if vp.rain is not None:
            return vp.rain.rate_mm_h
        if self.explicit:
            return 0.0
        rng = np.random.default_rng(_seed(self.seed, _IMPACT, vp.variant))
        return float(rng.uniform(*self.sampling.light_rain_mm_h))

    def dynamics(self, vp: VariantParams) -> DropDynamics:
        assert vp.drops is not None
        return DropDynamics(
            rain_rate_mm_h=self.impact_rate_mm_h(vp),
            exposure=self.cfg.glass_exposure,
            d_min_mm=self.cfg.drop_min_mm,
            contact_angle_deg=vp.drops.contact_angle_deg,
            hysteresis=self.cfg.hysteresis,
            wiper_period_s=self.cfg.wiper_period_s,
        )

    def frame(self, frame: int) -> list[FrameWeather]:
        dt = 1.0 / self.fps
        out = []
        for vp in self.base:
            haze = vp.haze
            row = np.zeros((), SEQUENCE_DTYPE)
            if haze is not None:
                row["haze_beta0"] = haze.beta
                beta = _ou_beta(
                    haze.beta,
                    _seed(self.seed, _HAZE, vp.haze_draw),
                    frame,
                    dt,
                    self.cfg.haze_drift_s,
                    self.cfg.haze_drift_sd,
                )
                haze = replace(haze, beta=beta)
            rain = vp.rain
            if rain is not None:
                rain = replace(rain, seed=_seed(rain.seed, _RAIN, frame))
            geometry = None
            if vp.drops is not None:
                dyn = self.dynamics(vp)
                state = drop_run(self.camera, vp.drops, dyn, dt, vp.rain_draw).at(frame)
                geometry = state.geometry()
                row["impact_rate_mm_h"] = dyn.rain_rate_mm_h
                row["contact_angle_min_deg"], row["contact_angle_max_deg"] = dyn.contact_angle_deg
                row["n_drops_now"], row["impacts"] = len(state), state.impacts
            row["sequence_seed"], row["sequence_frame"] = self.seed, frame
            row["time_s"], row["fps"] = frame / self.fps, self.fps
            row["haze_drift_s"], row["haze_drift_sd"] = (
                self.cfg.haze_drift_s,
                self.cfg.haze_drift_sd,
            )
            row["glass_exposure"], row["drop_min_mm"] = (
                self.cfg.glass_exposure,
                self.cfg.drop_min_mm,
            )
            row["hysteresis"], row["wiper_period_s"] = self.cfg.hysteresis, self.cfg.wiper_period_s
            out.append(FrameWeather(replace(vp, haze=haze, rain=rain), geometry, row))
        return out


# One SequenceWeather per (configuration, sequence, camera) in a process.
_WEATHER: OrderedDict = OrderedDict()


def sequence_weather(
    sampling: SamplingConfig,
    cfg: SequenceConfig,
    run_seed: int,
    ref: SequenceRef,
    camera: Camera,
) -> SequenceWeather:
    """The (cached) :class:`SequenceWeather` of sequence ``ref`` under run seed ``run_seed``."""
    key = (sampling.to_json(), cfg, int(run_seed), ref.id, float(ref.fps), camera.to_json())
    weather = _WEATHER.pop(key, None)
    if weather is None:
        weather = SequenceWeather(sampling, cfg, sequence_seed(run_seed, ref.id), camera, ref.fps)
    _WEATHER[key] = weather
    while len(_WEATHER) > _RUNS_MAX:
        _WEATHER.popitem(last=False)
    return weather


def replay(params_row: np.ndarray, seq_row: np.ndarray, camera: Camera) -> FrameWeather:
    """Reconstruct one stored frame's variant from its parameters row and its
    :data:`SEQUENCE_DTYPE` row alone: the haze and rain as stored, the drops simulated from the
    sequence's start to the frame (render it with ``FrameRenderer.render(params, drops)``)."""
    from weathergen.sampling import from_row

    vp = from_row(params_row)
    geometry = None
    if vp.drops is not None:
        dyn = DropDynamics(
            rain_rate_mm_h=float(seq_row["impact_rate_mm_h"]),
            exposure=float(seq_row["glass_exposure"]),
            d_min_mm=float(seq_row["drop_min_mm"]),
            contact_angle_deg=(
                float(seq_row["contact_angle_min_deg"]),
                float(seq_row["contact_angle_max_deg"]),
            ),
            hysteresis=float(seq_row["hysteresis"]),
            wiper_period_s=float(seq_row["wiper_period_s"]),
        )
        dt = 1.0 / float(seq_row["fps"])
        state = drop_run(camera, vp.drops, dyn, dt, vp.rain_draw).at(int(seq_row["sequence_frame"]))
        geometry = state.geometry()
    return FrameWeather(vp, geometry, np.asarray(seq_row))


def mor_m(beta: float) -> float:
    """Meteorological optical range (m) of extinction ``beta`` (1/m), for reports."""
    return visibility_m(beta)

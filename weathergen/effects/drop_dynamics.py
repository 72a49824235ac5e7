"""Lens drops over time: impacts, growth by coalescence, sliding and the wiper (pure functions).

The state is the drop population on the glass (:class:`DropState`: centre, footprint radius and
contact angle per drop, in the glass plane's frame of :mod:`weathergen.effects.drops`, x right,
y down along the glass, metres). :func:`step` advances it by ``dt`` seconds and takes an
explicit ``numpy.random.Generator``; nothing here renders or touches files. A state renders
with the existing drop renderer: ``trace_drops(camera, state.geometry(), ...)``.

The models, per step, in this order:

1. **Wiper.** With a period P > 0 s, a stroke at every t = n P (n >= 1) clears the glass; a
   stroke is taken as instantaneous (a real one sweeps the camera's patch in ~0.1 s).
2. **Sliding.** A sessile drop of volume V on glass inclined phi from the horizontal
   (phi = 90 deg - tilt, tilt 0 = a vertical lens cover) is held by contact-angle hysteresis:
   the retention force is F_ret = gamma w (cos theta_r - cos theta_a) (Furmidge 1962,
   J. Colloid Sci. 17:309; w = 2 r the drop's width, gamma = 0.072 N/m for water), and it
   slides once its weight along the glass F_g = rho g V sin(phi) exceeds it: the critical Bond
   number criterion rho g V sin(phi) / (gamma w) > delta_cos (ElSherbini & Jacobi 2004,
   J. Colloid Interface Sci. 273:556). With delta_cos = 0.2 (water on clean glass,
   theta_a ~ 45, theta_r ~ 25 deg) a 35-degree drop slides past r ~ 2.4 mm on a vertical glass.
   Above it, the drop moves down at the speed where the viscous force of its contact-line wedge
   balances the excess: F_g - F_ret = (3 ln(L/a) / theta) mu U w (de Gennes 1985, Rev. Mod.
   Phys. 57:827; ln(L/a) ~ 10, mu = 1e-3 Pa s), so U = (F_g - F_ret) theta / (3 ln(L/a) mu w):
   ~0.1-0.3 m/s for drops of 3-4 mm, as drops run down a window. A drop moves by U dt per step
   (with U of the state before the step); a drop below the critical size does not move at all.
   Airflow at speed (drops pushed along the glass) and the trail a sliding drop leaves are not
   modelled.
3. **Impacts.** Rain drops of diameter D (mm) fall at v(D) = 9.65 - 10.3 exp(-0.6 D) m/s
   (Atlas et al. 1973) with the Marshall-Palmer size distribution N(D) = 8000 exp(-Lambda D)
   per m^3 per mm, Lambda = 4.1 R^-0.21 per mm (R in mm/h). The number flux through a surface
   facing the rain is F = integral N(D) v(D) dD over [d_min, 6 mm], drops per m^2 per s
   (closed form in :func:`impact_flux`); the glass receives the share ``exposure`` of it (a
   dimensionless factor for its orientation, the vehicle's speed and any hood: 1 = a surface
   facing the rain; 0.02 by default, which puts a few tens of drops on a dash camera's patch of
   glass in a few seconds of moderate rain). Impacts on the visible glass area A (m^2) arrive as
   a Poisson process of rate F exposure A per second, uniformly over A, with diameters from
   the flux-weighted distribution N(D) v(D); each becomes a spherical cap of the rain drop's
   volume pi D^3 / 6 at a contact angle drawn from the range, so its footprint radius is
   r = (V / (pi f(theta)))^(1/3), f(theta) = (2 - 3 cos theta + cos^3 theta) / (3 sin^3 theta).
   Drops smaller than ``d_min_mm`` (0.5 mm) leave nothing visible at the glass's defocus.
4. **Growth and merging.** Drops grow by coalescence: any two whose footprints touch
   (centre distance < r_1 + r_2; an impact on a drop touches it) merge into one drop of the
   summed volume at the volume-weighted centroid, with the volume-weighted contact angle, its
   footprint radius from that volume; repeated until nothing touches. The merged drop keeps the
   id of its largest member. Evaporation is not modelled.
5. Drops whose footprint has left the visible glass are dropped from the state.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from weathergen.effects.drops import DropGeometry
from weathergen.effects.rain import D_MAX_MM, MP_N0, mp_lambda

SURFACE_TENSION = 0.072  # N/m, water at ~20 C
DENSITY = 1000.0  # kg/m^3
VISCOSITY = 1.0e-3  # Pa s
GRAVITY = 9.81  # m/s^2
WEDGE_LOG = 10.0  # ln(L/a) of de Gennes' contact-line wedge (macroscopic over molecular cut-off)


@dataclass(frozen=True)
class Glass:
    """The visible rectangle of the glass (metres, glass frame) and its tilt from vertical
    (degrees; 0 = a vertical lens cover, the incline from horizontal is 90 - tilt)."""

    x_range: tuple[float, float]
    y_range: tuple[float, float]
    tilt_deg: float = 0.0

    @property
    def area_m2(self) -> float:
        return (self.x_range[1] - self.x_range[0]) * (self.y_range[1] - self.y_range[0])

    @property
    def incline_rad(self) -> float:
        return float(np.radians(90.0 - self.tilt_deg))


@dataclass(frozen=True)
class DropDynamics:
    """Parameters of :func:`step`; see the module docstring for the models and units."""

    rain_rate_mm_h: float
    exposure: float = 0.02
    d_min_mm: float = 0.5
    contact_angle_deg: tuple[float, float] = (30.0, 45.0)
    hysteresis: float = 0.2  # cos(theta_r) - cos(theta_a)
    wiper_period_s: float = 0.0  # 0: no wiper


@dataclass
class DropState:
    """Drops on the glass at ``time_s`` after ``steps`` steps: centres (m), footprint radius (m),
    contact angle (rad) and a stable integer id per drop; ``impacts``: the impacts so far,
    ``next_id``: the id the next new drop gets."""

    x: np.ndarray
    y: np.ndarray
    radius_m: np.ndarray
    contact_angle_rad: np.ndarray
    ids: np.ndarray
    time_s: float = 0.0
    steps: int = 0
    impacts: int = 0
    next_id: int = 0
    wipes: int = 0
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.x.size)

    def geometry(self) -> DropGeometry:
        """The drops as the renderer takes them (:func:`weathergen.effects.drops.trace_drops`)."""
        return DropGeometry(self.x, self.y, self.radius_m, self.contact_angle_rad)

    @property
    def volume_m3(self) -> np.ndarray:
        return cap_volume(self.radius_m, self.contact_angle_rad)


def initial_state(geometry: DropGeometry) -> DropState:
    """A state holding the drops of ``geometry`` (ids 0..n-1) at time 0."""
    n = len(geometry)
    return DropState(
        geometry.x.astype(np.float64),
        geometry.y.astype(np.float64),
        geometry.radius_m.astype(np.float64),
        geometry.contact_angle_rad.astype(np.float64),
        np.arange(n, dtype=np.int64),
        next_id=n,
    )


def cap_shape(theta: np.ndarray) -> np.ndarray:
    """f(theta) of a spherical cap, V = pi r^3 f(theta) for footprint radius r."""
    c, s = np.cos(theta), np.sin(theta)
    return (2.0 - 3.0 * c + c**3) / (3.0 * s**3)


def cap_volume(radius_m: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Volume (m^3) of spherical caps of footprint radius ``radius_m`` and contact angle theta."""
    return np.pi * np.asarray(radius_m) ** 3 * cap_shape(np.asarray(theta))


def footprint_radius(volume_m3: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Footprint radius (m) of a cap of volume ``volume_m3`` at contact angle theta.

    >>> round(1e3 * float(footprint_radius(np.pi / 6 * 0.002**3, np.radians(35.0))), 2)
    2.02
    """
    return np.cbrt(np.asarray(volume_m3) / (np.pi * cap_shape(np.asarray(theta))))


def impact_flux(rate_mm_h: float, d_min_mm: float = 0.5, d_max_mm: float = D_MAX_MM) -> float:
    """Drops per m^2 per s through a surface facing the rain: the integral of
    N(D) v(D) dD over [d_min, d_max] mm, Marshall-Palmer N and Atlas v, in closed form.

    >>> round(impact_flux(10.0)), round(impact_flux(75.0))  # drops >= 0.5 mm, per m^2 per s
    (3114, 8546)
    """
    if rate_mm_h <= 0:
        return 0.0
    lam = mp_lambda(rate_mm_h)
    lam2 = lam + 0.6

    def part(k: float) -> float:
        return (np.exp(-k * d_min_mm) - np.exp(-k * d_max_mm)) / k

    return float(MP_N0 * (9.65 * part(lam) - 10.3 * part(lam2)))


def impact_rate(dyn: DropDynamics, glass: Glass) -> float:
    """Expected impacts per second on the visible glass: flux x exposure x area.

    >>> glass = Glass((-0.1, 0.1), (-0.05, 0.05))  # 0.02 m^2 of glass
    >>> round(impact_rate(DropDynamics(rain_rate_mm_h=10.0), glass), 2)  # exposure 0.02
    1.25
    """
    return impact_flux(dyn.rain_rate_mm_h, dyn.d_min_mm) * dyn.exposure * glass.area_m2


def sample_impact_diameters(
    rng: np.random.Generator, n: int, rate_mm_h: float, d_min_mm: float = 0.5
) -> np.ndarray:
    """``n`` diameters (mm) from the flux-weighted density N(D) v(D) on [d_min, 6 mm]:
    truncated-exponential proposals (Marshall-Palmer) accepted with probability v(D) / 9.65."""
    if n <= 0:
        return np.empty(0)
    lam = mp_lambda(rate_mm_h)
    out = np.empty(0)
    span = 1.0 - np.exp(-lam * (D_MAX_MM - d_min_mm))
    while out.size < n:
        m = 2 * (n - out.size) + 8
        d = d_min_mm - np.log1p(-rng.uniform(0.0, 1.0, m) * span) / lam
        v = 9.65 - 10.3 * np.exp(-0.6 * d)
        keep = rng.uniform(0.0, 9.65, m) < v
        out = np.concatenate([out, d[keep]])
    return out[:n]


def sliding_speed(state: DropState, dyn: DropDynamics, glass: Glass) -> np.ndarray:
    """Speed (m/s, down the glass) of each drop: 0 below the Furmidge retention, else the
    excess force over de Gennes' wedge friction (module docstring, step 2)."""
    if len(state) == 0:
        return np.zeros(0)
    width = 2.0 * state.radius_m
    weight = DENSITY * GRAVITY * state.volume_m3 * np.sin(glass.incline_rad)
    hold = SURFACE_TENSION * width * dyn.hysteresis
    friction = 3.0 * WEDGE_LOG / state.contact_angle_rad * VISCOSITY * width
    return np.maximum(weight - hold, 0.0) / friction


def critical_radius(theta: float, dyn: DropDynamics, glass: Glass) -> float:
    """The footprint radius (m) above which a drop of contact angle ``theta`` (rad) slides:
    rho g pi r^3 f(theta) sin(phi) = gamma 2 r delta_cos (inf on a horizontal glass).

    >>> vertical = Glass((-0.1, 0.1), (-0.05, 0.05))
    >>> round(1e3 * critical_radius(np.radians(35.0), DropDynamics(10.0), vertical), 2)  # mm
    2.4
    """
    s = np.sin(glass.incline_rad)
    if s <= 1e-12:
        return float("inf")
    f = float(cap_shape(np.asarray(theta)))
    return float(
        np.sqrt(2.0 * SURFACE_TENSION * dyn.hysteresis / (DENSITY * GRAVITY * np.pi * f * s))
    )


def _take(state: DropState, keep: np.ndarray) -> DropState:
    return replace(
        state,
        x=state.x[keep],
        y=state.y[keep],
        radius_m=state.radius_m[keep],
        contact_angle_rad=state.contact_angle_rad[keep],
        ids=state.ids[keep],
    )


def _components(n: int, i: np.ndarray, j: np.ndarray) -> tuple[int, np.ndarray]:
    """(count, label 0..count-1 per node) of the connected components of the graph on ``n``
    nodes with edges (i, j): minimum-label propagation with pointer jumping."""
    label = np.arange(n)
    while True:
        low = np.minimum(label[i], label[j])
        new = label.copy()
        np.minimum.at(new, i, low)
        np.minimum.at(new, j, low)
        new = new[new]
        if np.array_equal(new, label):
            break
        label = new
    roots, compact = np.unique(label, return_inverse=True)
    return int(roots.size), compact


def merge_touching(state: DropState) -> tuple[DropState, int]:
    """Coalesce every group of drops whose footprints touch (module docstring, step 4), until
    none does; returns the state and the number of merges. Survivors keep their order (a merged
    drop takes its largest member's place and id)."""
    merges = 0
    while len(state) > 1:
        dx = state.x[:, None] - state.x[None, :]
        dy = state.y[:, None] - state.y[None, :]
        reach = state.radius_m[:, None] + state.radius_m[None, :]
        touch = np.triu(dx * dx + dy * dy < reach * reach, 1)
        i, j = np.nonzero(touch)
        if i.size == 0:
            break
        n = len(state)
        k, label = _components(n, i, j)
        vol = state.volume_m3
        total = np.bincount(label, vol, k)
        cx = np.bincount(label, vol * state.x, k) / total
        cy = np.bincount(label, vol * state.y, k) / total
        theta = np.bincount(label, vol * state.contact_angle_rad, k) / total
        # the largest member of each group stands for it (ties: the first listed)
        order = np.lexsort((np.arange(n), -vol, label))
        first = np.ones(n, bool)
        first[1:] = label[order][1:] != label[order][:-1]
        lead = np.sort(order[first])
        g = label[lead]
        merges += n - k
        # a drop that touched nothing keeps its values exactly (no round-off of the centroid)
        alone = np.bincount(label, minlength=k)[g] == 1
        kept = _take(state, lead)
        state = replace(
            kept,
            x=np.where(alone, kept.x, cx[g]),
            y=np.where(alone, kept.y, cy[g]),
            radius_m=np.where(alone, kept.radius_m, footprint_radius(total[g], theta[g])),
            contact_angle_rad=np.where(alone, kept.contact_angle_rad, theta[g]),
        )
    return state, merges


def step(
    state: DropState, dyn: DropDynamics, glass: Glass, dt: float, rng: np.random.Generator
) -> DropState:
    """The state ``dt`` seconds later (module docstring: wiper, slide, impacts, merge, leave).

    ``rng`` is only drawn from here, so a state reached by the same steps with generators of the
    same seeds is the same, bit for bit."""
    t0, t1 = state.time_s, state.time_s + dt
    wipes = state.wipes
    period = dyn.wiper_period_s
    # strokes at t = n P; 1e-9 of a period absorbs the round-off of summed steps (10 x 0.1 s)
    if period > 0 and np.floor(t1 / period + 1e-9) > np.floor(t0 / period + 1e-9):
        state = _take(state, np.zeros(len(state), bool))
        wipes += 1
    speed = sliding_speed(state, dyn, glass)
    state = replace(state, y=state.y + speed * dt)
    n_new = int(rng.poisson(impact_rate(dyn, glass) * dt)) if dyn.rain_rate_mm_h > 0 else 0
    x = rng.uniform(glass.x_range[0], glass.x_range[1], n_new)
    y = rng.uniform(glass.y_range[0], glass.y_range[1], n_new)
    d_mm = sample_impact_diameters(rng, n_new, dyn.rain_rate_mm_h, dyn.d_min_mm)
    lo, hi = dyn.contact_angle_deg
    theta = np.radians(rng.uniform(lo, hi, n_new))
    r = footprint_radius(np.pi / 6.0 * (d_mm * 1e-3) ** 3, theta)
    new_ids = state.next_id + np.arange(n_new, dtype=np.int64)
    state = replace(
        state,
        x=np.concatenate([state.x, x]),
        y=np.concatenate([state.y, y]),
        radius_m=np.concatenate([state.radius_m, r]),
        contact_angle_rad=np.concatenate([state.contact_angle_rad, theta]),
        ids=np.concatenate([state.ids, new_ids]),
    )
    state, merges = merge_touching(state)
    (x0, x1), (y0, y1) = glass.x_range, glass.y_range
    inside = (
        (state.x + state.radius_m > x0)
        & (state.x - state.radius_m < x1)
        & (state.y + state.radius_m > y0)
        & (state.y - state.radius_m < y1)
    )
    state = _take(state, inside)
    return replace(
        state,
        time_s=t1,
        steps=state.steps + 1,
        impacts=state.impacts + n_new,
        next_id=state.next_id + n_new,
        wipes=wipes,
        stats={"impacts": n_new, "merges": merges, "left": int((~inside).sum())},
    )

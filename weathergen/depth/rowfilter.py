"""Edge-aware smoothing along image rows: the recursive domain-transform filter in 1-D.

Normalised convolution (Knutsson & Westin 1993) with the recursive filter of the domain
transform (Gastal & Oliveira, "Domain Transform for Edge-Aware Image and Video Processing",
SIGGRAPH 2011), along the rows only: each output is a positive-weight average of the weighted
inputs of its row, whose weight falls off with the distance measured along the image, where a
colour step counts as ``sigma_s / sigma_r`` pixels per unit. A value spreads along a row of
trees or a barrier, hardly across the side of a car whose outline is an edge in the image.

Units: ``sigma_s`` in pixels, ``sigma_r`` in the guide's units (RGB in [0, 1]).
"""

from __future__ import annotations

import numpy as np

ITERATIONS = 3


def smooth_rows(
    values: np.ndarray,
    weight: np.ndarray,
    guide: np.ndarray,
    sigma_s: float,
    sigma_r: float,
) -> np.ndarray:
    """Edge-aware, weight-normalised smoothing of ``values`` (H x W) along each row.

    ``weight`` (H x W, >= 0) says how much each input counts (0: not at all, it is filled
    from its row); ``guide`` is H x W x 3 uint8 RGB or float in [0, 1]. Three passes of a
    causal and an anti-causal recursive filter with the spatial sigma halved each time (the
    paper's schedule). Where a row holds no weight in reach, ``values`` is returned as given."""
    steps = 1.0 + (sigma_s / sigma_r) * _colour_steps(np.asarray(guide))
    w = np.asarray(weight, dtype=np.float64)
    # Column-major work arrays (W x H x 2, and the feedback W-1 x H x 2, the same for both
    # channels): the recursion steps along the columns, and each step then reads and writes
    # one contiguous block of 2H values in one pass instead of a column strided across the
    # whole image, with the blocks as a list of views (no indexing per step). The same
    # float64 operations in the same order as stepping the H x W x 2 signal directly, so the
    # same bits (tests/test_freespace.py, tests/test_speed_equivalence_depth.py).
    signal = np.stack([np.asarray(values, dtype=np.float64) * w, w], axis=-1)
    signal = np.ascontiguousarray(signal.transpose(1, 0, 2))
    n_cols = signal.shape[0]
    cols = list(signal)
    diff = np.empty_like(signal[0])
    for i in range(ITERATIONS):
        sigma_i = (
            sigma_s * np.sqrt(3.0) * 2.0 ** (ITERATIONS - i - 1) / np.sqrt(4.0**ITERATIONS - 1)
        )
        decay = np.exp(-np.sqrt(2.0) / sigma_i) ** steps  # H x W-1: feedback to the next pixel
        decay = np.repeat(decay.T[..., None], 2, axis=2)  # W-1 x H x 2
        feedback = list(decay)
        for x in range(1, n_cols):
            _step(cols[x], cols[x - 1], feedback[x - 1], diff)
        for x in range(n_cols - 2, -1, -1):
            _step(cols[x], cols[x + 1], feedback[x], diff)
    signal = signal.transpose(1, 0, 2)
    num, den = signal[..., 0], signal[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = num / den
    return np.where(den > 1e-6, out, values)


def _colour_steps(guide: np.ndarray) -> np.ndarray:
    """Sum over the channels of |guide[:, x + 1] - guide[:, x]| (H x W-1, float64, the guide
    in [0, 1]), channel by channel: the same additions in the same order as a sum over the
    last axis of the H x W-1 x C differences, without its slow short inner axis."""
    g = guide if guide.ndim == 3 else guide[..., None]

    def step(c: int) -> np.ndarray:
        plane = g[..., c].astype(np.float64)
        if guide.dtype == np.uint8:
            plane /= 255.0
        return np.abs(np.diff(plane, axis=1))

    total = step(0)
    for c in range(1, g.shape[2]):
        total += step(c)
    return total


def _step(current: np.ndarray, previous: np.ndarray, decay: np.ndarray, diff: np.ndarray) -> None:
    """One step of the recursive filter, in place: current += decay * (previous - current)
    (``diff`` is the scratch block)."""
    np.subtract(previous, current, out=diff)
    np.multiply(diff, decay, out=diff)
    np.add(current, diff, out=current)

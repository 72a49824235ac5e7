"""Small helpers shared by the effects: dtype round trips, sRGB <-> linear light, and the
C allocator's setting for frame-sized arrays (:func:`keep_freed_memory`)."""

from __future__ import annotations

import ctypes
import functools
import os
from collections.abc import Callable

import cv2
import numpy as np


def to_float(image: np.ndarray) -> np.ndarray:
    """uint8 -> float32 in [0, 1]; float input is returned as float32 unchanged in scale."""
    if image.dtype == np.uint8:
        return image.astype(np.float32) * np.float32(1.0 / 255.0)
    return np.asarray(image, dtype=np.float32)


def to_uint8(image: np.ndarray, in_place: bool = False) -> np.ndarray:
    """float in [0, 1] -> uint8, rounded to nearest and saturated (one OpenCV pass).

    ``in_place``: the negative values of a float32 ``image`` the caller no longer needs are
    clamped in it instead of in a new array."""
    img = np.asarray(image, dtype=np.float32)
    # np.maximum into a new array (one pass; a copy first and the maximum in place was two)
    floor = np.maximum(img, np.float32(0.0), out=img if in_place else None)
    return cv2.convertScaleAbs(floor, alpha=255.0)


def keeps_dtype(fn: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """Run an effect on float32 [0, 1]; give uint8 back when it was called with uint8."""

    @functools.wraps(fn)
    def wrapper(image: np.ndarray, *args, **kwargs) -> np.ndarray:
        if image.dtype == np.uint8:
            return to_uint8(fn(to_float(image), *args, **kwargs))
        return fn(np.asarray(image, dtype=np.float32), *args, **kwargs)

    return wrapper


def expand3(plane: np.ndarray) -> np.ndarray:
    """H x W -> H x W x 3 float32 copy (much faster to combine with RGB than broadcasting)."""
    p = np.asarray(plane, dtype=np.float32)
    return cv2.merge([p, p, p])


def cv_scalar(
    value: float | tuple[float, float, float] | np.ndarray,
) -> tuple[float, float, float, float]:
    """A scalar or RGB triple as an OpenCV Scalar (per-channel constant, no broadcasting cost)."""
    v = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,))
    return (float(v[0]), float(v[1]), float(v[2]), 0.0)


def mix(
    image: np.ndarray,
    target: np.ndarray | tuple,
    alpha3: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """image + alpha3 * (target - image) on float32 RGB; ``target`` an image or a cv_scalar.

    ``out``: an array of the image's shape to compute into (it may be ``target``); by default a
    new one."""
    # OpenCV's stubs type src1 as a Mat only; it also takes a Scalar tuple (cv_scalar).
    d = cv2.subtract(target, image, dst=out)  # type: ignore[arg-type]
    cv2.multiply(d, alpha3, dst=d)
    return cv2.add(image, d, dst=d)


def toward(image: np.ndarray, target: tuple, keep3: np.ndarray) -> np.ndarray:
    """(image - target) * keep3 + target: keep a fraction ``keep3`` of the image, rest -> target."""
    # OpenCV's stubs type src2 as a Mat only; it also takes a Scalar tuple (cv_scalar).
    d = cv2.subtract(image, target)  # type: ignore[call-overload]
    cv2.multiply(d, keep3, dst=d)
    return cv2.add(d, target, dst=d)


def _at_least(image: np.ndarray, floor: float, out: np.ndarray | None = None) -> np.ndarray:
    """max(image, floor) as a float32 array of the image's shape (``out``, which may be the
    image, or a new one): one OpenCV pass, a quarter of np.maximum's time (whose NaN checks
    are the difference; a NaN becomes ``floor``). ``floor`` must be a float32 value."""
    x = np.asarray(image, dtype=np.float32)
    return cv2.max(x, cv_scalar(floor), dst=np.empty_like(x) if out is None else out)


def exp_in_place(x: np.ndarray) -> np.ndarray:
    """exp of a C-contiguous float32 array of any shape, in place, through OpenCV's vectorised
    exp: on one thread a sixth of np.exp's time, within ~2e-7 relative of the exact value (np.exp:
    ~2e-7); exp(-inf) = 0.

    >>> exp_in_place(np.float32([0.0, -1.0, -np.inf])).round(4)
    array([1.    , 0.3679, 0.    ], dtype=float32)
    """
    if x.dtype != np.float32 or not x.flags.c_contiguous:
        raise ValueError(f"exp_in_place needs a C-contiguous float32 array, not {x.dtype}")
    flat = x.reshape(-1)  # a view: OpenCV sees one column, whatever the shape
    cv2.exp(flat, dst=flat)
    return x


def _power(x: np.ndarray, p: float) -> np.ndarray:
    """x ** p in place for positive float32 ``x``: exp(p ln x) through OpenCV's vectorised
    log and exp, half of cv2.pow's time; the relative error (at most ~1e-6 on the sRGB
    curve's range) is cv2.pow's own, so an 8-bit code moves by at most 1 and rarely."""
    cv2.log(x, dst=x)
    x *= np.float32(p)
    return cv2.exp(x, dst=x)


def srgb_to_linear(image: np.ndarray) -> np.ndarray:
    """sRGB-encoded float32 in [0, 1] -> linear light, float32.

    The power segment of the sRGB curve (IEC 61966-2-1), ((x + 0.055) / 1.055)^2.4, over the
    whole range: below its 0.04045 junction it differs from the standard's linear toe by less
    than 0.001 in linear value, and :func:`linear_to_srgb` inverts it exactly.

    >>> srgb_to_linear(np.float32([0.5, 1.0])).round(3)  # mid-grey code: 21 % of the light
    array([0.214, 1.   ], dtype=float32)
    """
    x = _at_least(image, 0.0)
    x += np.float32(0.055)
    x *= np.float32(1 / 1.055)
    return _power(x, 2.4)


_LINEAR_FLOOR = np.float32((0.055 / 1.055) ** 2.4)  # srgb_to_linear(0): the least linear value


def linear_to_srgb(image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Linear light float32 -> sRGB-encoded float32, the inverse of :func:`srgb_to_linear`;
    into ``out`` (float32, the image's shape; it may be the image), by default a new array."""
    y = _power(_at_least(image, float(_LINEAR_FLOOR), out=out), 1 / 2.4)
    y *= np.float32(1.055)
    y -= np.float32(0.055)
    return y


# glibc mallopt parameters (malloc.h) and the values keep_freed_memory sets
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 32 * 2**20  # glibc's largest: blocks below it come from the heap
TRIM_THRESHOLD_BYTES = 512 * 2**20  # free memory the heap keeps at its top before giving back
_MALLOC_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")
_malloc_state: list[bool] = []  # [whether the setting took], once tried


def keep_freed_memory() -> bool:
    """Let this process's C allocator reuse freed frame-sized blocks instead of returning them
    to the system; True where the setting took (glibc), False elsewhere (a no-op).

    Rendering a frame allocates and frees a few dozen arrays of 2-6 MB (a 1024 x 512 plane or
    RGB float image). With glibc's defaults each is a fresh ``mmap``, or heap memory trimmed
    back on every ``free``, and its 1,500 pages fault in, zero-filled, at first touch: measured
    here ~1,000 page faults and 3-6 ms per array, which tripled the cost of a
    subtract-multiply-add (``mix``: 5.6 -> 1.7 ms CPU). Blocks under 32 MB now come from the
    heap (:data:`MMAP_THRESHOLD_BYTES`) and up to 512 MB of free heap stays mapped
    (:data:`TRIM_THRESHOLD_BYTES`), so a long run's memory stays at its peak, where the
    memory check (``pipeline.FRAME_BYTES_PER_PX``) already counts it. Only where and how
    memory is got changes; no value computed does. Left alone where the environment sets
    glibc's malloc itself (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``,
    ``GLIBC_TUNABLES``). Done once per process, and only by weathergen's own commands
    (``synth``'s :func:`~weathergen.pipeline.render_frame`, ``render``): a library user's
    process (a DataLoader with :mod:`weathergen.transforms`, a training run) keeps its own
    allocator settings unless it calls this."""
    if _malloc_state:
        return _malloc_state[0]
    ok = False
    if not any(os.environ.get(k) for k in _MALLOC_ENV):
        try:
            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError):  # not glibc (macOS, Windows)
            mallopt = None
        if mallopt is not None:
            mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
            ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
                mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
            )
    _malloc_state.append(ok)
    return ok

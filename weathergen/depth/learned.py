"""A learned monocular depth network (ONNX, run with onnxruntime), put into metres on the road.

For frames without a scan, :func:`weathergen.depth.monocular.monocular_depth` can run a depth
network the user exported to ONNX (``weathergen synth --depth-model FILE.onnx``) instead of
using the ground prior's depth alone. Nothing is downloaded; the file is the user's.

Input: RGB in [0, 1] normalised with the ImageNet mean and std (mean 0.485, 0.456, 0.406; std
0.229, 0.224, 0.225), the convention of Depth Anything V2 and MiDaS, N x 3 x H x W with N = 1.
The image is resized (bicubic) to the model's static input H x W; where those axes are dynamic,
to the image's own size rounded to multiples of 14 (the ViT patch of those models). The output,
(N, H, W) or (N, 1, H, W), is resized back to the image size (bilinear).

Kinds (:data:`KINDS`):

- ``relative``: affine-invariant inverse depth (Depth Anything V2, MiDaS): 1/z = s pred + t
  with unknown s, t;
- ``metric``: metres up to a scale (a metric model on a camera whose focal length differs from
  its training cameras'): z = s pred.

:func:`align_to_ground` finds s (and t) on the pixels the prior labels free road, whose depth
is the flat-road z = f_y h / (v - v_h). The fits are robust and weight every road row the same
(see there). The sky stays +inf.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from runkit.atomicio import sha256_file
from weathergen.errors import DatasetError

KINDS = ("relative", "metric")
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
PATCH_PX = 14  # ViT patch of Depth Anything / DINOv2: dynamic inputs are multiples of it
MAX_DEPTH_M = 200.0  # as the ground prior's far cap
MIN_DEPTH_M = 0.1
MIN_ROAD_PIXELS = 200
MIN_ROAD_ROWS = 8
MIN_EXPLAINED = 0.5  # least share of the road's row-to-row change of log depth a fit explains
HUBER_K = 1.345  # Huber threshold in robust standard deviations (95 % efficiency)
TUKEY_C = 4.685  # Tukey biweight threshold, the same
IRLS_ITERATIONS = 20

# One onnxruntime session per process and file, opened on first use (the dataset objects that
# hold a DepthModel are pickled to worker processes; each opens its own).
_SESSIONS: dict[str, Any] = {}


class AlignmentError(ValueError):
    """The prediction could not be fitted to the road; ``reason`` says why in one word for the
    frame's record: ``"few-road"``, ``"scale"`` (not positive) or ``"unexplained"`` (the fit
    explains too little of the road's depth)."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


_THREADS: list[int] = []  # this process's onnxruntime intra-op threads, once set


def set_threads(n: int) -> None:
    """Sessions opened from now on in this process use ``n`` intra-op threads (synth's pool
    workers: 1 each, as for OpenCV, so N workers do not run N x all cores)."""
    _THREADS[:] = [max(1, int(n))]


def _open_session(path: str) -> Any:
    import onnxruntime as ort  # type: ignore[import-untyped]

    available = ort.get_available_providers()
    providers = ["CPUExecutionProvider"]
    if "CUDAExecutionProvider" in available:
        providers.insert(0, "CUDAExecutionProvider")
    options = ort.SessionOptions()
    if _THREADS:
        options.intra_op_num_threads = _THREADS[0]
    try:
        return ort.InferenceSession(path, sess_options=options, providers=providers)
    except Exception as err:  # onnxruntime's own exception types (InvalidProtobuf, Fail...)
        raise DatasetError(path, f"not a loadable ONNX model ({_first_line(err)})") from None


class DepthModel:
    """An ONNX depth network at ``path`` whose output is of ``kind`` (:data:`KINDS`).

    Holds only the path and kind (picklable); the onnxruntime session is opened once per
    process (CUDA provider when onnxruntime has it, else the CPU) by :meth:`session`.
    """

    def __init__(self, path: str | os.PathLike, kind: str = "relative", sha256: str | None = None):
        if kind not in KINDS:
            raise ValueError(f"depth model kind must be one of {', '.join(KINDS)}, got {kind!r}")
        self.path = str(Path(path).resolve())
        self.kind = kind
        self.sha256 = sha256  # the file's digest when the run began (None: not checked)

    def __repr__(self) -> str:
        return f"DepthModel({self.path!r}, kind={self.kind!r})"

    def session(self) -> Any:
        """This process's onnxruntime session of the file (opened and checked on first call);
        DatasetError naming the file when it is missing, not ONNX, or not an image network."""
        sess = _SESSIONS.get(self.path)
        if sess is None:
            if not Path(self.path).is_file():
                raise DatasetError(self.path, "depth model file not found")
            sess = _open_session(self.path)
            inputs, outputs = sess.get_inputs(), sess.get_outputs()
            shape = list(inputs[0].shape) if inputs else []
            channels = shape[1] if len(shape) == 4 else None
            if len(inputs) != 1 or len(shape) != 4 or (isinstance(channels, int) and channels != 3):
                raise DatasetError(
                    self.path,
                    f"expected one N x 3 x H x W image input, got {[i.shape for i in inputs]}",
                )
            if not outputs or len(outputs[0].shape) not in (3, 4):
                raise DatasetError(
                    self.path,
                    f"expected an (N, H, W) or (N, 1, H, W) output, got "
                    f"{[o.shape for o in outputs]}",
                )
            _SESSIONS[self.path] = sess
        return sess

    def input_size(self, height: int, width: int) -> tuple[int, int]:
        """(H, W) in pixels the network is fed for an image of ``height x width``."""
        return model_input_size(self.session().get_inputs()[0].shape, height, width)

    def predict(self, image: np.ndarray) -> np.ndarray:
        """The network's raw output (float32 H x W, the model's units: inverse depth up to an
        affine map for ``relative``, metres up to a scale for ``metric``) for ``image``
        (uint8 RGB H x W x 3), at the image's size."""
        sess = self.session()
        h, w = image.shape[:2]
        inp = sess.get_inputs()[0]
        x = preprocess(image, self.input_size(h, w))
        if inp.type == "tensor(float16)":
            x = x.astype(np.float16)
        try:
            out = sess.run([sess.get_outputs()[0].name], {inp.name: x})[0]
        except Exception as err:  # onnxruntime's own exception types
            raise DatasetError(self.path, f"inference failed ({_first_line(err)})") from None
        try:
            return output_to_map(np.asarray(out), (h, w))
        except ValueError as err:
            raise DatasetError(self.path, str(err)) from None


def load_depth_model(
    path: str | os.PathLike, kind: str = "relative", sha256: str | None = None
) -> DepthModel:
    """A :class:`DepthModel` whose file has been opened and checked in this process (so that a
    bad file fails before any frame is read: DatasetError naming it). ``sha256``: the digest the
    file must still have (``synth`` records it in its configuration, so a file swapped under
    the same name is an error, never a run that mixes two networks)."""
    model = DepthModel(path, kind, sha256)
    if sha256 is not None and Path(model.path).is_file():
        found = sha256_file(model.path)
        if found != sha256:
            raise DatasetError(
                model.path,
                f"depth model file changed (SHA-256 {found[:12]}..., the run's is "
                f"{sha256[:12]}...)",
            )
    model.session()
    return model


def model_input_size(shape: list, height: int, width: int) -> tuple[int, int]:
    """(H, W) pixels to feed a network whose input ``shape`` is N x 3 x H x W (ints, or strings /
    None for dynamic axes) for an image of ``height x width``: the static size where given,
    else the image's rounded to a multiple of :data:`PATCH_PX` (at least one patch)."""

    def axis(value: Any, image_px: int) -> int:
        if isinstance(value, int) and value > 0:
            return value
        return max(PATCH_PX, int(round(image_px / PATCH_PX)) * PATCH_PX)

    return axis(shape[2], height), axis(shape[3], width)


def preprocess(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """float32 1 x 3 x H x W network input of ``image`` (uint8 RGB): resized (bicubic) to
    ``size_hw``, scaled to [0, 1] and normalised with the ImageNet mean and std."""
    h, w = size_hw
    if image.shape[:2] != (h, w):
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_CUBIC)
    x = (image.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def output_to_map(output: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """The first map of a network output (N, H, W) or (N, 1, H, W) as float32 H x W, resized
    (bilinear) to ``size_hw``; ValueError for any other shape."""
    if output.ndim == 4 and output.shape[1] == 1:
        out = output[0, 0]
    elif output.ndim == 3:
        out = output[0]
    else:
        raise ValueError(f"output of shape {output.shape}: expected (N, H, W) or (N, 1, H, W)")
    out = np.ascontiguousarray(out, dtype=np.float32)
    h, w = size_hw
    if out.shape != (h, w):
        out = cv2.resize(out, (w, h), interpolation=cv2.INTER_LINEAR)
    return out


def row_weights(road: np.ndarray) -> np.ndarray:
    """Weight of each road pixel (float64, row-major order of ``road``'s True pixels):
    1 / (road pixels in its row), so that every road row counts once.

    The road is widest in the nearest rows and narrows towards the horizon, so per pixel the
    few metres in front of the car would decide the fit; per row, the rows are evenly spaced in
    inverse depth (1/z = (v - v_h) / (f_y h)) and the far road counts as much as the near."""
    counts = road.sum(axis=1)
    rows = np.nonzero(road)[0]
    return 1.0 / counts[rows].astype(np.float64)


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The weighted median of ``values`` (the smallest value with half the weight at or below)."""
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, 0.5 * cum[-1])])


def row_medians(values: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The (lower) median of ``values`` in each distinct row of ``rows``, in row order."""
    order = np.lexsort((values, rows))
    counts = np.unique(rows, return_counts=True)[1]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return values[order][starts + (counts - 1) // 2]


def _irls(
    x: np.ndarray,
    y: np.ndarray,
    weights: np.ndarray,
    redescending: bool,
    start: tuple[float, float] | None = None,
    iterations: int = IRLS_ITERATIONS,
) -> tuple[float, float]:
    """(s, t) of y ~ s x + t by iteratively reweighted least squares, each point weighted by
    ``weights`` times its Huber (:data:`HUBER_K`) or, ``redescending``, Tukey biweight
    (:data:`TUKEY_C`) weight; residual scale = 1.4826 x their weighted median absolute value.
    ``start``: the first residuals are this line's (else an unweighted-by-residual fit's)."""
    a = np.stack([x, np.ones_like(x)], axis=1)
    s, t = start if start is not None else (np.nan, np.nan)
    w = weights
    for _ in range(iterations):
        if np.isfinite(s):
            r = np.abs(y - (s * x + t))
            sigma = 1.4826 * weighted_median(r, weights)
            if not sigma > 0:
                break
            if redescending:
                u = r / (TUKEY_C * sigma)
                w = weights * np.where(u < 1.0, (1.0 - u**2) ** 2, 0.0)
            else:
                u = r / (HUBER_K * sigma)
                w = weights * np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1.0))
            if not w.sum() > 0:
                break
        sw = np.sqrt(w)
        (s, t), *_ = np.linalg.lstsq(a * sw[:, None], y * sw, rcond=None)
    return float(s), float(t)


def robust_affine(
    x: np.ndarray, y: np.ndarray, rows: np.ndarray, weights: np.ndarray
) -> tuple[float, float]:
    """(s, t) of y ~ s x + t over points on image ``rows``, robustly, each point weighted by
    ``weights`` (:func:`row_weights`).

    Start: a Huber IRLS line through each row's median x and median y (one point a row: a
    minority of wrong pixels in any row, a car or a shadow, does not move it). Then every
    point, Tukey biweight IRLS from that line: gross outliers get no weight at all."""
    start = _irls(row_medians(x, rows), row_medians(y, rows), np.ones(len(np.unique(rows))), False)
    return _irls(x, y, weights, True, start=start)


def explained_share(fitted: np.ndarray, target: np.ndarray, rows: np.ndarray) -> float:
    """R^2 of the row medians of ``fitted`` against those of ``target`` (values on image
    ``rows``; log depths, so that a ratio counts the same near and far): 1 - sum (t - f)^2 /
    sum (t - mean t)^2 over the rows. A fit that collapsed to one depth (a near car taken
    for road pulls a robust line flat) explains ~0, a right one ~1."""
    f, t = row_medians(fitted, rows), row_medians(target, rows)
    total = float(np.sum((t - t.mean()) ** 2))
    if total <= 0.0:
        return 0.0
    return 1.0 - float(np.sum((t - f) ** 2)) / total


def align_to_ground(
    prediction: np.ndarray,
    kind: str,
    ground_depth: np.ndarray,
    road: np.ndarray,
    sky: np.ndarray,
    max_depth_m: float = MAX_DEPTH_M,
) -> tuple[np.ndarray, dict]:
    """Metric z-depth (float32 metres H x W, +inf on ``sky``) of a network ``prediction``
    (H x W) of ``kind``, fitted to ``ground_depth`` (metres) on the ``road`` pixels, and the
    fit's record: ``depth_model_kind``, ``depth_model_scale``, ``depth_model_shift`` and
    ``depth_model_residual`` (the row-weighted median of |z_fit - z_ground| / z_ground on the
    road).

    - ``relative`` (inverse depth up to an affine map): s pred + t ~ 1 / z_ground, residuals
      in inverse depth (1/m), :func:`robust_affine` (row medians, then Tukey IRLS) with every
      road row weighted the same (:func:`row_weights`). In inverse depth the flat-road
      prior's own errors are an affine map too (a horizon row off by dv shifts 1/z by
      dv / (f_y h), a wrong camera height scales it), and its rows are evenly spaced. s (1/m
      per model unit) must come out positive (a relative model's output grows with
      nearness). z = 1 / (s pred + t); inverse depth at or below 1 / ``max_depth_m`` gives
      ``max_depth_m``.
    - ``metric`` (metres up to a scale): s = the row-weighted median of z_ground / pred, the
      L1 fit of log z = log s + log pred, robust to half the road being wrong; the shift is 0
      (a metric model's error on a camera it was not trained for is its focal length, a
      scale; a shift in depth is not determined well by the road alone). z = s pred.

    Every non-sky pixel is finite, in [:data:`MIN_DEPTH_M`, ``max_depth_m``] (an invalid
    prediction, non-finite or for ``metric`` not positive, gives ``max_depth_m``). Road
    pixels used: ``road`` and not ``sky``, with a finite positive ground depth and a finite
    prediction. Fewer than :data:`MIN_ROAD_PIXELS`
    of them, or on fewer than :data:`MIN_ROAD_ROWS` rows, or a non-positive scale: raises
    :class:`AlignmentError` saying which.
    """
    if kind not in KINDS:
        raise ValueError(f"depth model kind must be one of {', '.join(KINDS)}, got {kind!r}")
    pred = np.asarray(prediction, dtype=np.float64)
    z_ground = np.asarray(ground_depth, dtype=np.float64)
    sky = np.asarray(sky, dtype=bool)
    if not pred.shape == z_ground.shape == road.shape == sky.shape:
        raise ValueError(
            f"prediction {pred.shape}, ground depth {z_ground.shape}, road {road.shape} and "
            f"sky {sky.shape} must have one shape"
        )
    use = road & ~sky & np.isfinite(z_ground) & (z_ground > 0) & np.isfinite(pred)
    n_rows = int(use.any(axis=1).sum())
    if use.sum() < MIN_ROAD_PIXELS or n_rows < MIN_ROAD_ROWS:
        raise AlignmentError(
            f"too few road pixels to fit the depth model ({int(use.sum())} on {n_rows} rows; "
            f"at least {MIN_ROAD_PIXELS} on {MIN_ROAD_ROWS} rows needed)",
            "few-road",
        )
    weights = row_weights(use)
    p, zg = pred[use], z_ground[use]
    finite = np.isfinite(pred)
    if kind == "relative":
        s, t = robust_affine(p, 1.0 / zg, np.nonzero(use)[0], weights)
        if not s > 0:
            raise AlignmentError(
                f"fitted scale {s:.3g} is not positive: the output does not grow with "
                "nearness as inverse depth does (a metric model? --depth-model-kind metric)",
                "scale",
            )
        inv = s * np.where(finite, pred, 0.0) + t
        inv = np.where(finite, inv, 0.0)
        z = 1.0 / np.maximum(inv, 1.0 / max_depth_m)
    else:
        ratio_ok = p > 0
        if ratio_ok.sum() < MIN_ROAD_PIXELS:
            raise AlignmentError(
                f"too few road pixels with a positive metric prediction ({int(ratio_ok.sum())})",
                "few-road",
            )
        s = weighted_median(zg[ratio_ok] / p[ratio_ok], weights[ratio_ok])
        t = 0.0
        if not s > 0:
            raise AlignmentError(f"fitted scale {s:.3g} is not positive", "scale")
        valid = finite & (pred > 0)
        z = np.where(valid, s * np.where(valid, pred, 1.0), max_depth_m)
    z = np.clip(z, MIN_DEPTH_M, max_depth_m)
    rows = np.nonzero(use)[0]
    explained = explained_share(np.log(z[use]), np.log(zg), rows)
    if not explained >= MIN_EXPLAINED:
        raise AlignmentError(
            f"the fitted depth explains {explained:.0%} of the road's change of log depth from "
            f"row to row (at least {MIN_EXPLAINED:.0%} needed): the road the fit saw is not "
            "all road, or the model does not see it as one",
            "unexplained",
        )
    residual = weighted_median(np.abs(z[use] - zg) / zg, weights)
    depth = np.where(sky, np.inf, z).astype(np.float32)
    fit = {
        "depth_model_kind": kind,
        "depth_model_scale": float(s),
        "depth_model_shift": float(t),
        "depth_model_residual": float(residual),
    }
    return depth, fit

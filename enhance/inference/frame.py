"""Inference helpers for real frames: padding, tiling, and torch / onnxruntime / OpenVINO runners.

Conventions: an image is float32 H x W x 3 RGB in [0, 1] (``enhance_image``); a network input is
float32 N x 3 x H x W in [0, 1] with H, W multiples of ``MULTIPLE`` = 4 (``PAD_MODE``,
``MULTIPLE``: ``enhance.models.frame_padding``, what every registered model's ``ModelInfo``
declares; a runner of an exported file does not know its model).  Sizes are in pixels.

Padding (``enhance.padding``): bottom / right by reflection (edge replication where the frame is
too small to reflect), cropped back after the network, so the output has the input's size.

Tiling (``tile > 0``): the padded frame is cut into ``tile`` x ``tile`` cores (the last row /
column of cores may be smaller); each core is run with a halo of ``overlap`` pixels on every side
(clipped at the frame border) and only the core is kept (the halo is cropped, not blended).  Core
and halo sizes are rounded up to multiples of 4, so every window starts on the 4-pixel grid of
the whole frame and strided models see the same sampling phase as on the whole frame.  In eval
mode (BatchNorm uses its running statistics, a per-pixel affine map) a window's output equals the
whole-frame output wherever the window holds the whole receptive field, i.e. the result is the
whole-frame one except for the truncation of receptive fields wider than the halo, at tile
borders; with ``overlap`` >= the receptive-field radius the two agree to float rounding.  Peak
memory is that of one window of (tile + 2 overlap)^2 pixels, plus the frame itself on the CPU.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from enhance.inference.stream import stream_for
from enhance.models import frame_padding
from enhance.padding import crop_back, pad_to_multiple, round_up

MULTIPLE, PAD_MODE = frame_padding()
DEFAULT_OVERLAP = 32

# N x 3 x h x w float32 CPU tensor in [0, 1] -> same shape, float32 CPU, not clamped
Runner = Callable[[torch.Tensor], torch.Tensor]
# progress within one frame: (units done, units in all), units = tiles or output rows
Progress = Callable[[int, int], None]


def tile_windows(length: int, tile: int, overlap: int) -> list[tuple[int, int, int, int]]:
    """(core start, core end, window start, window end) along one axis of ``length`` pixels.

    ``tile`` <= 0 or >= ``length``: one window covering everything.  The cores partition
    [0, length); each window is its core widened by ``overlap`` on both sides, clipped."""
    if tile <= 0 or tile >= length:
        return [(0, length, 0, length)]
    out = []
    for c0 in range(0, length, tile):
        c1 = min(c0 + tile, length)
        out.append((c0, c1, max(0, c0 - overlap), min(length, c1 + overlap)))
    return out


def run_tiled(
    runner: Runner,
    x: torch.Tensor,
    tile: int = 0,
    overlap: int = DEFAULT_OVERLAP,
    multiple: int = MULTIPLE,
    progress: Progress | None = None,
) -> torch.Tensor:
    """``runner`` on N x 3 x H x W (CPU float32, any H, W), whole or in tiles; same-shape output,
    float32 on the CPU, not clamped.  ``tile`` / ``overlap`` in pixels (rounded up to
    multiples of ``multiple``); ``tile`` = 0: the whole frame in one call.  ``progress`` is
    called after each tile with (tiles done, tiles); a whole frame reports the rows of a
    streamed :class:`TorchRunner` (:func:`within_frame`), else nothing."""
    if tile < 0 or overlap < 0:
        raise ValueError(f"tile and overlap must be >= 0, got {tile}, {overlap}")
    xp, size = pad_to_multiple(x, multiple, PAD_MODE)
    hp, wp = xp.shape[-2:]
    rows = tile_windows(hp, round_up(tile, multiple), round_up(overlap, multiple))
    cols = tile_windows(wp, round_up(tile, multiple), round_up(overlap, multiple))
    if len(rows) == 1 and len(cols) == 1:
        stream = _streamed(runner)
        if stream is None or progress is None:
            return crop_back(runner(xp), size)
        stream.on_rows = progress
        try:
            return crop_back(runner(xp), size)
        finally:
            stream.on_rows = None
    out = torch.empty_like(xp)
    done, total = 0, len(rows) * len(cols)
    for r0, r1, wr0, wr1 in rows:
        for c0, c1, wc0, wc1 in cols:
            y = runner(xp[..., wr0:wr1, wc0:wc1].contiguous())
            out[..., r0:r1, c0:c1] = y[..., r0 - wr0 : r1 - wr0, c0 - wc0 : c1 - wc0]
            done += 1
            if progress is not None:
                progress(done, total)
    return crop_back(out, size)


def _streamed(runner: Runner):
    """The :class:`enhance.inference.stream.StreamedModel` a runner runs, or None."""
    from enhance.inference.stream import StreamedModel

    model = getattr(runner, "model", None)
    return model if isinstance(model, StreamedModel) else None


def within_frame(runner: Runner, height: int, width: int, tile: int = 0) -> str:
    """What a frame of ``height`` x ``width`` px reports while it runs: "tiles" (``tile`` cuts
    it into more than one), "rows" (a streamed runner, frame at least its ``min_width``) or ""
    (one pass with no progress inside: onnxruntime, a network that does not stream, a GPU)."""
    hp, wp = round_up(height, MULTIPLE), round_up(width, MULTIPLE)
    t = round_up(tile, MULTIPLE)
    if tile > 0 and (t < hp or t < wp):
        return "tiles"
    stream = _streamed(runner)
    return "rows" if stream is not None and wp >= stream.min_width else ""


class TorchRunner:
    """A PyTorch model as a :data:`Runner`: moves each batch to ``device`` (channels_last), runs it
    under ``torch.autocast`` for ``amp`` in none | bf16 | fp16, returns float32 on the CPU.
    ``fuse``: run ``enhance.inference.fuse.deploy(model)`` (BatchNorm folded, activations fused;
    equal to the
    eval-mode model to ~1e-6 in float32, 2-3x faster on the CPU).
    ``stream_rows``: run the frame in strips of this many rows through ``enhance.inference.stream``
    (exact; memory bounded by the frame width, not its area); 0 = the whole frame at once;
    None = automatic (``enhance.inference.stream.stream_for``: 16 rows on the CPU for a network that
    streams, ours and PReNet, and frames at least 768 pixels wide, else whole frames).
    ``streamed`` says whether the runner streams, ``stream_note`` why not where asked."""

    def __init__(
        self,
        model: nn.Module,
        device: str | torch.device = "cpu",
        amp: str = "none",
        fuse: bool = True,
        stream_rows: int | None = None,
    ):
        from enhance.engine.runtime import autocast_dtype
        from enhance.inference.fuse import deploy

        self.device = torch.device(device)
        model = model.to(self.device, memory_format=torch.channels_last).eval()
        self.model = deploy(model) if fuse else model
        self.amp_dtype = autocast_dtype(amp, self.device)
        self.model, self.streamed, self.stream_note = stream_for(
            self.model, self.device, stream_rows
        )

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast(
            self.device.type,
            dtype=self.amp_dtype or torch.float32,
            enabled=self.amp_dtype is not None,
        ):
            x = x.to(self.device, non_blocking=True).contiguous(memory_format=torch.channels_last)
            y = self.model(x)
        return y.float().cpu()


class OnnxRunner:
    """An ONNX file as a :data:`Runner` (onnxruntime; the graph's first input and output, as
    ``enhance export`` writes them: ``degraded`` -> ``enhanced``).

    device: 'cpu', 'cuda' / 'cuda:K' (CUDAExecutionProvider, an error if onnxruntime lacks it) or
    'auto' (CUDA when onnxruntime offers it).  threads: intra-op threads (None = onnxruntime's)."""

    def __init__(self, path: str | os.PathLike, device: str = "cpu", threads: int | None = None):
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise ValueError(
                "--backend onnxruntime needs onnxruntime: pip install onnxruntime"
            ) from e
        available = ort.get_available_providers()
        providers: list = ["CPUExecutionProvider"]
        if device.startswith("cuda") or device == "auto":
            if "CUDAExecutionProvider" in available:
                index = int(device.split(":")[1]) if ":" in device else 0
                providers.insert(0, ("CUDAExecutionProvider", {"device_id": index}))
            elif device != "auto":
                raise ValueError(
                    f"--device {device}: onnxruntime has no CUDAExecutionProvider "
                    f"(available: {', '.join(available)}); install onnxruntime-gpu or use cpu"
                )
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types
            raise ValueError(f"{path}: not a loadable ONNX model ({type(e).__name__}: {e})") from e
        self.input = self.session.get_inputs()[0].name
        self.output = self.session.get_outputs()[0].name
        self.providers = self.session.get_providers()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        feed = {self.input: np.ascontiguousarray(x.numpy(), dtype=np.float32)}
        return torch.from_numpy(self.session.run([self.output], feed)[0])


class OpenVinoRunner:
    """An OpenVINO model file (IR .xml as ``enhance export --format openvino`` writes it, or an
    ONNX file) as a :data:`Runner`: OpenVINO's CPU plugin, float32 inference precision, one
    stream, ``threads`` inference threads (None = OpenVINO's choice); see
    ``enhance.inference.export.openvino_compiled``.  The graph's first input and output.  device:
    'cpu'
    or 'auto' (both the CPU plugin); CUDA is an error.  A missing ``openvino`` module is a
    ValueError telling how to install the extra."""

    def __init__(self, path: str | os.PathLike, device: str = "cpu", threads: int | None = None):
        from enhance.inference.export import openvino_compiled

        if device not in ("cpu", "auto"):
            raise ValueError(f"--device {device}: --backend openvino runs on the CPU here")
        try:
            self.compiled = openvino_compiled(path, threads)
        except ValueError:
            raise
        except Exception as e:  # OpenVINO raises RuntimeError with a long C++ trace
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise ValueError(
                f"{path}: not a model OpenVINO can load ({type(e).__name__}: {first})"
            ) from e
        self.request = self.compiled.create_infer_request()
        self.threads = self.compiled.get_property("INFERENCE_NUM_THREADS")
        self.providers = [f"OpenVINO CPU, {self.threads} thread(s)"]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        out = self.request.infer({0: np.ascontiguousarray(x.numpy(), dtype=np.float32)})[0]
        return torch.from_numpy(np.array(out, dtype=np.float32, copy=True))  # own the memory


def enhance_image(
    model: nn.Module | Runner,
    image: np.ndarray,
    tile: int = 0,
    overlap: int = DEFAULT_OVERLAP,
    amp: str = "none",
    device: str | torch.device = "cpu",
    progress: Progress | None = None,
) -> np.ndarray:
    """Enhance one float32 H x W x 3 RGB image in [0, 1]; float32 H x W x 3 in [0, 1] (clamped).

    ``model``: an ``nn.Module`` (run on ``device`` under ``amp``) or a :data:`Runner` (then
    ``amp`` / ``device`` are the runner's business and ignored).  ``tile`` / ``overlap``: see the
    module docstring (pixels; ``tile`` = 0 is one forward pass of the whole padded frame).
    ``progress``: called with (tiles or rows done, in all) as the frame runs (:func:`run_tiled`)."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 image, got shape {image.shape}")
    runner = TorchRunner(model, device, amp) if isinstance(model, nn.Module) else model
    x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32).transpose(2, 0, 1))
    y = run_tiled(runner, x[None], tile=tile, overlap=overlap, progress=progress)
    return np.ascontiguousarray(y[0].clamp(0, 1).numpy().transpose(1, 2, 0))


def load_runner(
    checkpoint: str | os.PathLike,
    backend: str = "auto",
    device: str = "auto",
    amp: str = "none",
    threads: int | None = None,
    export_size: tuple[int, int] = (64, 64),
    stream_rows: int | None = None,
) -> tuple[Runner, dict]:
    """(runner, description) for an enhance checkpoint (.pt), an exported ``.onnx`` file or an
    OpenVINO IR (``.xml`` beside its ``.bin``).

    backend: 'torch', 'onnxruntime', 'openvino' or 'auto' (onnxruntime for .onnx, openvino for
    .xml, else torch).  A checkpoint run with onnxruntime or openvino is first exported (legacy
    exporter, dynamic H / W, WIDTH x HEIGHT ``export_size`` example) to a temporary ONNX file,
    which OpenVINO reads directly (as it reads an ``.onnx`` given with --backend openvino).
    ``stream_rows``: see :class:`TorchRunner` (torch only).  Raises ValueError / OSError with a
    message naming the file for a missing, unreadable or incompatible checkpoint."""
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    suffix = path.suffix.lower()
    is_onnx, is_ir = suffix == ".onnx", suffix == ".xml"
    if backend == "auto":
        backend = "onnxruntime" if is_onnx else "openvino" if is_ir else "torch"
    if backend not in ("torch", "onnxruntime", "openvino"):
        raise ValueError(f"--backend must be torch, onnxruntime or openvino, got {backend!r}")
    if is_onnx and backend == "torch":
        raise ValueError(f"{path}: an ONNX file runs with --backend onnxruntime, not torch")
    if is_ir and backend != "openvino":
        raise ValueError(f"{path}: an OpenVINO IR runs with --backend openvino, not {backend}")
    if backend != "torch" and amp != "none":
        raise ValueError("--amp applies to --backend torch only (the exported graph is float32)")
    if backend != "torch" and stream_rows:
        raise ValueError("--stream-rows applies to --backend torch only (use --tile)")
    make: Callable[..., Runner] = OpenVinoRunner if backend == "openvino" else OnnxRunner
    if backend == "openvino":
        from enhance.inference.export import import_openvino

        import_openvino("--backend openvino")  # before any export: one line when it is missing
    info = {"checkpoint": str(path), "backend": backend, "model": path.name}
    if is_onnx or is_ir:
        runner = make(path, device, threads)
        info["device"] = runner.providers[0]
        return runner, info

    import zipfile

    from enhance.engine.checkpoint import model_from_checkpoint
    from enhance.engine.runtime import resolve_device

    if not zipfile.is_zipfile(path):  # torch.save's format; torch.load's own message is long
        raise ValueError(
            f"{path}: not an enhance checkpoint (not a PyTorch archive); expected a .pt from "
            "enhance train or an .onnx / .xml from enhance export"
        )
    dev = resolve_device(device) if backend == "torch" else torch.device("cpu")
    try:
        model, ckpt = model_from_checkpoint(path, dev)
    except (RuntimeError, TypeError, KeyError) as e:  # wrong keys / kwargs for the model
        raise ValueError(
            f"{path}: cannot build the model it names ({type(e).__name__}: {e})"
        ) from e
    info["model"] = ckpt["model_name"]
    if backend == "torch":
        info["device"] = str(dev)
        runner = TorchRunner(model, dev, amp, stream_rows=stream_rows)
        info["stream_rows"] = runner.model.rows if runner.streamed else 0
        if runner.stream_note:
            info["stream_note"] = runner.stream_note
        return runner, info

    import tempfile

    from enhance.inference.export import export_model

    with tempfile.TemporaryDirectory(prefix="enhance-apply-") as tmp:
        onnx_path = Path(tmp) / f"{path.stem}.onnx"
        export_model(
            model, onnx_path, "onnx", size=export_size, check=False, dynamic=True, exporter="legacy"
        )
        runner = make(onnx_path, device, threads)  # the session holds the graph in memory
    info["device"] = runner.providers[0]
    return runner, info


def quantize(image: np.ndarray, bit_depth: int = 8) -> np.ndarray:
    """float H x W x 3 RGB in [0, 1] -> RGB uint8 (or uint16 for ``bit_depth`` 16), rounded."""
    if bit_depth not in (8, 16):
        raise ValueError(f"bit depth must be 8 or 16, got {bit_depth}")
    top = 255.0 if bit_depth == 8 else 65535.0
    return np.rint(np.clip(image, 0, 1) * top).astype(np.uint8 if bit_depth == 8 else np.uint16)

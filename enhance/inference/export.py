"""``enhance export``: a checkpoint as ONNX, OpenVINO IR or TorchScript, checked against PyTorch.

The exported graph maps ``degraded`` (N x 3 x H x W float32 in [0, 1]) to ``enhanced`` (same
shape, the final stage's estimate, not clamped); the model is in eval mode (BatchNorm uses its
running statistics).  ONNX: opset 18 via ``torch.onnx.export`` (the TorchDynamo exporter), batch,
height and width dynamic (H, W multiples of 4, for deraindrop); ``--static`` fixes the shape
(several times faster to export), ``--exporter legacy`` uses the deprecated TorchScript-based
exporter (opset 17).  OpenVINO IR (``--format openvino``, the optional ``openvino`` extra): that
ONNX export converted by ``openvino.convert_model`` and saved by ``openvino.save_model`` with
float32 weights (``compress_to_fp16=False``; OpenVINO's default would halve them to float16), as
``NAME.xml`` (the graph) and ``NAME.bin`` (the weights) side by side, with the ONNX file's
dynamic axes (``?, 3, ?, ?``) or, ``--static``, its fixed shape.

The check.  The file is written under a temporary name and run on seeded random inputs in [0, 1]
(for ONNX and OpenVINO IR also on a second size, to exercise the dynamic axes) with onnxruntime's
CPU provider / OpenVINO's CPU plugin (float32 inference precision: on CPUs with bf16 units its
default would be bf16) / ``torch.jit.load``.  Its output is compared with three runs of the
model given to the check: PyTorch float32 in the contiguous layout (``max_abs_diff``, the
runtime vs PyTorch) and in channels_last, and a float64 copy of the model, the ground truth (the
exact function up to float64 rounding).  Numbers (largest absolute differences over all inputs
and pixels): ``runtime_vs_fp64``; ``torch_vs_fp64``, PyTorch's own float32 error (the larger of
its two layouts), i.e. how much float32 rounding alone moves this model's output;
``torch_channels_last_vs_contiguous``.  An output of the wrong shape or a non-finite one is an
infinite difference, so a file of another model, or one that is never run, cannot pass.

Verdicts.  "OK": all three <= ``ATOL`` = 1e-4.  Otherwise the runtime is judged against the
model's own float32 sensitivity: it is faithful when ``runtime_vs_fp64`` <= max(ATOL,
``ILL_FACTOR`` (4) x ``torch_vs_fp64``), i.e. no further from the exact output than a few times
PyTorch's own float32 run is; then "OK-FP32-LIMITED" (passes) while ``torch_vs_fp64`` <=
``FP32_LIMIT`` = 1e-3 (a quarter of an 8-bit level), "ILL-CONDITIONED" (fails: the model's
float32 output is off by more than that in any float32 runtime, PyTorch included) beyond it.  An
unfaithful runtime is "MISMATCH" (fails).  A file that passes is renamed to the requested name;
one that fails is kept as ``<stem>.mismatch<suffix>`` beside it (the requested name is not
written; a file already there is left untouched); ``--no-check`` writes it unchecked.  An IR is
the pair ``.xml`` + ``.bin``, renamed ``.bin`` first, then ``.xml``, the file a reader opens.

Why 1e-4 holds, and when it cannot.  A float32 operation rounds by up to 2^-24 ~ 6e-8 of its
result and the network passes each rounding on multiplied by its gain from there to the output.
Images are in [0, 1], so 1e-4 is 0.026 of an 8-bit level; a well-conditioned network (the
baselines, untrained nets, the tests' trained 2-stage tiny ours33) ends up ~1e-6 from float64 in
any float32 runtime, and onnxruntime, PyTorch contiguous and channels_last (different kernels
and summation orders) agree to 1e-7 - 1e-5.  Trained ours33 / ours71 checkpoints are worse
conditioned, by construction: in eval mode a conv-BN-ReLU whose running statistics match its
activations multiplies relative perturbations by ~sqrt(pi / (pi - 1)) = 1.21 (the next
BatchNorm removes the ReLU output's per-channel mean, a third of its energy, and rescales the
rest, perturbations included, back to unit variance; measured 1.19 on a random 40-layer chain),
ours33's longest path is 58 such layers per stage, and the three recursive stages compound it.
Untrained BatchNorms (running mean 0, var 1) do not normalise, the activations shrink instead,
and the error with them.  Measured at 256 x 128 on ours33 trained 30 steps on the demo shards
(float64 input-to-output gain; PyTorch float32 vs float64; onnxruntime vs float64):
``residual=False``, lr 1e-3: gain 1.6e6 (~100 per stage), 0.55, 0.41 (ILL-CONDITIONED; PyTorch
contiguous vs channels_last 0.31); ``residual=True`` (default), lr 1e-4: gain 290, 1.3e-4,
9.2e-5 (OK-FP32-LIMITED; onnxruntime vs PyTorch 1.5e-4).  BatchNorm running variances were not
near zero (smallest 1.2e-2 and 2.1e-3), so ``eps`` plays no part.
"""

from __future__ import annotations

import copy
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from runkit.atomicio import atomic_open

FORMATS = ("onnx", "openvino", "torchscript")
SUFFIX = {"onnx": ".onnx", "openvino": ".xml", "torchscript": ".ts"}
ATOL = 1e-4
ILL_FACTOR = 4.0  # a runtime this many times PyTorch's own float32 error from float64 is faithful
FP32_LIMIT = 1e-3  # PyTorch's own float32 error above this (1/4 of an 8-bit level): unusable
OPSET = 18


class ImageOnly(nn.Module):
    """``forward(x)`` -> the model's final image (drops the keyword arguments)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


def _sizes(size: tuple[int, int]) -> list[tuple[int, int]]:
    w, h = size
    return [(w, h), (max(16, w // 2 // 4 * 4), max(16, h // 2 // 4 * 4))]


def export_onnx(
    model: nn.Module,
    path: Path,
    size: tuple[int, int],
    dynamic: bool = True,
    exporter: str = "dynamo",
) -> None:
    """Write ``model`` as ONNX.  exporter: 'dynamo' (torch.export based, the default of current
    PyTorch) or 'legacy' (the TorchScript-based one, deprecated but ~3x faster with dynamic axes).
    dynamic: batch, height and width dynamic (multiples of 4 with dynamo, for deraindrop)."""
    import logging

    logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # "torchvision is not installed"
    w, h = size
    x = torch.rand(1, 3, h, w)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if exporter == "legacy":
            axes = {0: "batch", 2: "height", 3: "width"}
            torch.onnx.export(
                ImageOnly(model).eval(),
                (x,),
                str(tmp),
                dynamo=False,
                input_names=["degraded"],
                output_names=["enhanced"],
                dynamic_axes={"degraded": axes, "enhanced": axes} if dynamic else None,
                opset_version=17,
            )
            os.replace(tmp, path)
            return
        if exporter != "dynamo":
            raise ValueError(f"exporter must be 'dynamo' or 'legacy', got {exporter!r}")
        shapes = None
        if dynamic:
            batch = torch.export.Dim("batch", min=1, max=64)
            height = torch.export.Dim("height4", min=4, max=1024)
            width = torch.export.Dim("width4", min=4, max=2048)
            shapes = {"x": {0: batch, 2: 4 * height, 3: 4 * width}}
        prog = torch.onnx.export(
            ImageOnly(model).eval(),
            (x,),
            dynamo=True,
            input_names=["degraded"],
            output_names=["enhanced"],
            dynamic_shapes=shapes,
            opset_version=OPSET,
            external_data=False,
            verbose=False,
        )
    prog.save(str(tmp))
    os.replace(tmp, path)


OPENVINO_HINT = "pip install 'weathergen-enhance[openvino]' (or: pip install openvino)"


def import_openvino(what: str = "--format openvino"):
    """The ``openvino`` module, or a ValueError telling how to install the optional extra."""
    try:
        import openvino
    except ImportError as e:
        raise ValueError(f"{what} needs OpenVINO, an optional extra: {OPENVINO_HINT}") from e
    return openvino


def ir_files(xml: str | os.PathLike) -> tuple[Path, Path]:
    """An OpenVINO IR's two files: (``NAME.xml``, ``NAME.bin``)."""
    xml = Path(xml)
    return xml, xml.with_suffix(".bin")


def export_openvino(
    model: nn.Module,
    path: Path,
    size: tuple[int, int],
    dynamic: bool = True,
    exporter: str = "dynamo",
) -> None:
    """Write ``model`` as OpenVINO IR ``path`` (.xml) + its .bin: the ONNX export (module
    docstring) converted with ``openvino.convert_model``, float32 weights."""
    import tempfile

    ov = import_openvino()
    with tempfile.TemporaryDirectory(prefix="enhance-export-") as tmp:
        onnx = Path(tmp) / "model.onnx"
        export_onnx(model, onnx, size, dynamic=dynamic, exporter=exporter)
        converted = ov.convert_model(str(onnx))
    xml, bin_ = ir_files(path)
    tmp_xml = xml.with_name(f".{xml.stem}.tmp-{os.getpid()}.xml")
    try:
        ov.save_model(converted, str(tmp_xml), compress_to_fp16=False)
        _replace_ir(tmp_xml, xml)
    finally:
        for f in ir_files(tmp_xml):
            f.unlink(missing_ok=True)


def _replace_ir(src: Path, dst: Path) -> None:
    """Rename the IR ``src`` (.xml + .bin) to ``dst``: the weights first, the graph last."""
    os.replace(ir_files(src)[1], ir_files(dst)[1])
    os.replace(src, dst)


def openvino_compiled(path: str | os.PathLike, threads: int | None = None):
    """An OpenVINO model file (IR .xml or ONNX) compiled for the CPU plugin in float32 with
    ``threads`` inference threads (None: OpenVINO's own choice), latency mode (one stream),
    threads not pinned to cores (on a shared machine a pinned thread waits for its core)."""
    ov = import_openvino("--backend openvino")
    config: dict = {
        "INFERENCE_PRECISION_HINT": "f32",
        "PERFORMANCE_HINT": "LATENCY",
        "ENABLE_CPU_PINNING": False,
    }
    if threads:
        config["INFERENCE_NUM_THREADS"] = int(threads)
    core = ov.Core()
    return core.compile_model(core.read_model(str(path)), "CPU", config)


def export_torchscript(model: nn.Module, path: Path, size: tuple[int, int]) -> None:
    w, h = size
    x = torch.rand(1, 3, h, w)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(ImageOnly(model).eval(), x, check_trace=False)
    with atomic_open(path) as f:
        torch.jit.save(traced, f)


def _max_abs(got: np.ndarray, ref: np.ndarray) -> float:
    """max |got - ref|; a shape mismatch or a non-finite value is an infinite difference."""
    got, ref = np.asarray(got, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    if got.shape != ref.shape:
        return float("inf")
    d = np.abs(got - ref)
    return float(d.max()) if d.size and np.isfinite(d).all() else float("inf")


def compare(model: nn.Module, run, inputs: list[torch.Tensor]) -> dict:
    """Compare ``run(x)`` (the exported file, a numpy array or tensor) with the model on each
    input: PyTorch float32 contiguous and channels_last, and a float64 copy (the reference).
    Returns the largest differences, the reference's output range and the verdict (see the
    module docstring); ``model`` is not modified."""
    m32 = copy.deepcopy(model).float().cpu().eval()
    m_cl = copy.deepcopy(m32).to(memory_format=torch.channels_last)
    m64 = copy.deepcopy(m32).double()
    res = {
        "max_abs_diff": 0.0,  # runtime vs PyTorch float32 (contiguous)
        "runtime_vs_fp64": 0.0,
        "torch_vs_fp64": 0.0,  # PyTorch float32 (contiguous or channels_last) vs float64
        "torch_channels_last_vs_contiguous": 0.0,
    }
    lo, hi = float("inf"), -float("inf")
    for x in inputs:
        x = x.float().contiguous()
        with torch.no_grad():
            ref = m64(x.double()).numpy()
            pt = m32(x).numpy()
            pt_cl = m_cl(x.contiguous(memory_format=torch.channels_last)).contiguous().numpy()
        got = run(x)
        got = got.detach().numpy() if isinstance(got, torch.Tensor) else np.asarray(got)
        for key, val in (
            ("max_abs_diff", _max_abs(got, pt)),
            ("runtime_vs_fp64", _max_abs(got, ref)),
            ("torch_vs_fp64", max(_max_abs(pt, ref), _max_abs(pt_cl, ref))),
            ("torch_channels_last_vs_contiguous", _max_abs(pt_cl, pt)),
        ):
            res[key] = max(res[key], val)
        lo, hi = min(lo, float(ref.min())), max(hi, float(ref.max()))
    res["fp64_output_range"] = [lo, hi]
    res["atol"] = ATOL
    res["verdict"] = verdict(res)
    res["ok"] = res["verdict"] in ("OK", "OK-FP32-LIMITED")
    return res


def verdict(res: dict) -> str:
    """The check's verdict from :func:`compare`'s numbers (see the module docstring).

    'OK': runtime, PyTorch contiguous / channels_last and float64 all within ATOL.
    'OK-FP32-LIMITED': PyTorch's own float32 error ``e`` = torch_vs_fp64 exceeds ATOL but not
    FP32_LIMIT, and the runtime is within max(ATOL, ILL_FACTOR * e) of float64.
    'ILL-CONDITIONED': as the previous, with ``e`` > FP32_LIMIT (fails).
    'MISMATCH': the runtime is further from float64 than that (fails)."""
    noise, err = res["torch_vs_fp64"], res["runtime_vs_fp64"]
    if max(res["max_abs_diff"], err, noise) <= ATOL:
        return "OK"
    if not (np.isfinite(noise) and err <= max(ATOL, ILL_FACTOR * noise)):
        return "MISMATCH"
    return "OK-FP32-LIMITED" if noise <= FP32_LIMIT else "ILL-CONDITIONED"


def check_onnx(
    model: nn.Module, path: Path, size: tuple[int, int], seed: int = 0, dynamic: bool = True
) -> dict:
    """Run the ONNX file at ``path`` with onnxruntime (CPU) on seeded random inputs at ``size``
    (and half of it if dynamic) and :func:`compare` it with ``model``."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(seed)
    inputs = [torch.rand(1, 3, h, w, generator=g) for w, h in _sizes(size)[: 2 if dynamic else 1]]
    return compare(model, lambda x: sess.run(["enhanced"], {"degraded": x.numpy()})[0], inputs)


def check_openvino(
    model: nn.Module, path: Path, size: tuple[int, int], seed: int = 0, dynamic: bool = True
) -> dict:
    """Run the OpenVINO IR at ``path`` (CPU plugin, float32) on the inputs :func:`check_onnx`
    uses and :func:`compare` it with ``model``."""
    compiled = openvino_compiled(path)
    request = compiled.create_infer_request()
    g = torch.Generator().manual_seed(seed)
    inputs = [torch.rand(1, 3, h, w, generator=g) for w, h in _sizes(size)[: 2 if dynamic else 1]]

    def run(x):
        return np.array(request.infer({0: x.numpy()})[0], copy=True)

    return compare(model, run, inputs)


def check_torchscript(model: nn.Module, path: Path, size: tuple[int, int], seed: int = 0) -> dict:
    """Run the TorchScript file at ``path`` on a seeded random input and :func:`compare` it."""
    loaded = torch.jit.load(str(path))
    g = torch.Generator().manual_seed(seed)
    w, h = size

    def run(x):
        with torch.no_grad():
            return loaded(x)

    return compare(model, run, [torch.rand(1, 3, h, w, generator=g)])


def mismatch_path(path: str | os.PathLike) -> Path:
    """Where a file that failed the check is kept: ``<stem>.mismatch<suffix>`` beside it (an
    IR's .bin beside its .xml likewise)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.mismatch{path.suffix}")


def export_model(
    model: nn.Module,
    out: str | os.PathLike,
    fmt: str = "onnx",
    size: tuple[int, int] = (256, 128),
    check: bool = True,
    dynamic: bool = True,
    exporter: str = "dynamo",
) -> dict:
    """Export ``model`` (eval mode, CPU, fp32) to ``out`` and check it (module docstring).

    Returns ``path`` (where the file is), ``requested_path``, and with ``check`` the
    :func:`compare` numbers, ``verdict`` and ``ok``.  A file failing the check is not written to
    ``out`` but kept at :func:`mismatch_path` (``path`` says so)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    out = Path(out)
    if fmt == "openvino":
        import_openvino()  # before the export: a missing extra is one line, not a traceback
        if out.suffix.lower() != ".xml":
            raise ValueError(f"{out}: an OpenVINO IR is NAME.xml (with NAME.bin beside it)")
    model = model.float().cpu().eval()
    out.parent.mkdir(parents=True, exist_ok=True)
    target = out.with_name(f".{out.stem}.unchecked-{os.getpid()}{out.suffix}") if check else out
    files = ir_files if fmt == "openvino" else (lambda p: (Path(p),))
    try:
        if fmt == "onnx":
            export_onnx(model, target, size, dynamic=dynamic, exporter=exporter)
        elif fmt == "openvino":
            export_openvino(model, target, size, dynamic=dynamic, exporter=exporter)
        else:
            export_torchscript(model, target, size)
        res = {"path": str(out), "requested_path": str(out), "format": fmt, "size": list(size)}
        res["atol"] = ATOL
        if check:
            if fmt == "onnx":
                res.update(check_onnx(model, target, size, dynamic=dynamic))
            elif fmt == "openvino":
                res.update(check_openvino(model, target, size, dynamic=dynamic))
            else:
                res.update(check_torchscript(model, target, size))
            final = out if res["ok"] else mismatch_path(out)
            if fmt == "openvino":
                _replace_ir(target, final)
            else:
                os.replace(target, final)
            res["path"] = str(final)
    finally:
        if check:
            for f in files(target):
                f.unlink(missing_ok=True)
    return res


def export_checkpoint(
    checkpoint: str | os.PathLike,
    fmt: str = "onnx",
    out: str | os.PathLike | None = None,
    size: tuple[int, int] = (256, 128),
    check: bool = True,
    dynamic: bool = True,
    exporter: str = "dynamo",
) -> dict:
    from enhance.engine.checkpoint import model_from_checkpoint

    model, ckpt = model_from_checkpoint(checkpoint, "cpu")
    if out is None:
        out = Path(checkpoint).with_suffix(SUFFIX.get(fmt, ".onnx"))
    res = export_model(model, out, fmt, size, check, dynamic, exporter)
    res["model"] = ckpt["model_name"]
    return res

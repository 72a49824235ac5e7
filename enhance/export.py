"""``enhance export``: a trained checkpoint as ONNX or TorchScript, checked against PyTorch.

The exported graph maps ``degraded`` (N x 3 x H x W float32 in [0, 1]) to ``enhanced`` (same
shape, the final stage's estimate, not clamped); the model is in eval mode (BatchNorm uses its
running statistics).  ONNX: opset 18 via ``torch.onnx.export`` (the TorchDynamo exporter), batch,
height and width dynamic (H, W multiples of 4, for deraindrop); ``--static`` fixes the shape
(several times faster to export), ``--exporter legacy`` uses the deprecated TorchScript-based
exporter (opset 17).  After writing, the file is run on a
random input (and, for ONNX, on a second size to exercise the dynamic axes) with onnxruntime's
CPU provider / ``torch.jit.load`` and compared with the PyTorch output: the check passes when the
largest absolute difference is below ``ATOL`` = 1e-4 (fp32; images in [0, 1], i.e. 0.026 of an
8-bit level; typical differences are ~1e-6).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

FORMATS = ("onnx", "torchscript")
ATOL = 1e-4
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


def export_torchscript(model: nn.Module, path: Path, size: tuple[int, int]) -> None:
    w, h = size
    x = torch.rand(1, 3, h, w)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(ImageOnly(model).eval(), x, check_trace=False)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    traced.save(str(tmp))
    os.replace(tmp, path)


def check_onnx(
    model: nn.Module, path: Path, size: tuple[int, int], seed: int = 0, dynamic: bool = True
) -> float:
    """Largest |onnxruntime - PyTorch| on random inputs at ``size`` (and half of it if dynamic)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(seed)
    worst = 0.0
    for w, h in _sizes(size)[: 2 if dynamic else 1]:
        x = torch.rand(1, 3, h, w, generator=g)
        with torch.no_grad():
            ref = model(x).numpy()
        got = sess.run(["enhanced"], {"degraded": x.numpy()})[0]
        worst = max(worst, float(np.abs(got - ref).max()))
    return worst


def check_torchscript(model: nn.Module, path: Path, size: tuple[int, int], seed: int = 0) -> float:
    loaded = torch.jit.load(str(path))
    g = torch.Generator().manual_seed(seed)
    w, h = size
    x = torch.rand(1, 3, h, w, generator=g)
    with torch.no_grad():
        return float((loaded(x) - model(x)).abs().max())


def export_model(
    model: nn.Module,
    out: str | os.PathLike,
    fmt: str = "onnx",
    size: tuple[int, int] = (256, 128),
    check: bool = True,
    dynamic: bool = True,
    exporter: str = "dynamo",
) -> dict:
    """Export ``model`` (eval mode, CPU, fp32) to ``out``; return the path and the check result."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    model = model.float().cpu().eval()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "onnx":
        export_onnx(model, out, size, dynamic=dynamic, exporter=exporter)
    else:
        export_torchscript(model, out, size)
    res = {"path": str(out), "format": fmt, "size": list(size), "atol": ATOL}
    if check:
        if fmt == "onnx":
            diff = check_onnx(model, out, size, dynamic=dynamic)
        else:
            diff = check_torchscript(model, out, size)
        res["max_abs_diff"] = diff
        res["ok"] = diff <= ATOL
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
    from enhance.train import model_from_checkpoint

    model, ckpt = model_from_checkpoint(checkpoint, "cpu")
    if out is None:
        ext = ".onnx" if fmt == "onnx" else ".ts"
        out = Path(checkpoint).with_suffix(ext)
    res = export_model(model, out, fmt, size, check, dynamic, exporter)
    res["model"] = ckpt["model_name"]
    return res

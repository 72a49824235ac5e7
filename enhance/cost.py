"""Parameter and MAC counting in the convention of the paper's Table 4 (old ``thop`` 0.0.31).

``count_cost(model, size=(1024, 512))`` runs one batch-1 forward with forward hooks on every leaf
module and sums, per call (a module run k times counts k times):

* Conv / ConvTranspose (1-3d): ``out.numel() * (in_channels / groups * prod(kernel) + bias)``; for a
  transposed conv this is thop's formula too (it over-counts a stride-2 deconv 4x: out elements x in
  channels x kernel), kept because Table 4 was counted so;
* BatchNorm: 2 per input element; LeakyReLU / ELU / PReLU: 1 per element (thop's ``count_relu``);
* AvgPool: 1 per output element; AdaptiveAvgPool: (prod(in / out size) + 1) per output element;
* Linear: in_features per output element; Upsample: nearest 0, (bi)linear 11 per output element
  (thop); ReLU, ReLU6, Sigmoid, Tanh, padding, Dropout, Identity and functional ops (cat, +, *): 0.

``flops = 2 * macs``.  With these rules the reference implementations give Table 4 exactly
(PReNet 531.51 G with its 6 iterations, RESCAN 258.57 G with its 4 stages, DeRaindrop 716.39 G); the
paper's own nets are counted per single recursive stage (models expose ``paper_cost_kwargs``, e.g.
``{"stages": 1}``, applied when ``paper_convention=True``).

By default the forward runs on the ``meta`` device (a deep copy of the model; shapes only, no
arithmetic), so 1024 x 512 costs milliseconds; ``device="cpu"`` (or "cuda") runs it for real and
gives the same numbers.  ``size`` is (W, H) as in the paper's "1024x512"; the input is
1 x 3 x H x W.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch import nn

# Table 4 of the paper at 1024x512: "FLOPs (G)" as printed (thop MACs) and params in millions.
TABLE4: dict[str, dict[str, float]] = {
    "rescan": {"gmacs": 258.57, "mparams": 0.15},
    "deraindrop": {"gmacs": 716.39, "mparams": 6.24},
    "prenet": {"gmacs": 531.51, "mparams": 0.16},
    "ours33": {"gmacs": 57.02, "mparams": 0.11},
    "ours71": {"gmacs": 146.16, "mparams": 0.28},
}

_CONV = (
    nn.Conv1d,
    nn.Conv2d,
    nn.Conv3d,
    nn.ConvTranspose1d,
    nn.ConvTranspose2d,
    nn.ConvTranspose3d,
)
_BN = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)
_ACT1 = (nn.LeakyReLU, nn.ELU, nn.PReLU)
_AVG = (nn.AvgPool1d, nn.AvgPool2d, nn.AvgPool3d)
_ADAVG = (nn.AdaptiveAvgPool1d, nn.AdaptiveAvgPool2d, nn.AdaptiveAvgPool3d)


def _first(t: Any) -> torch.Tensor | None:
    if isinstance(t, torch.Tensor):
        return t
    if isinstance(t, (tuple, list)) and t:
        return _first(t[0])
    return None


def module_macs(m: nn.Module, inp: torch.Tensor, out: torch.Tensor) -> int:
    """MACs of one call of leaf module ``m`` (thop 0.0.31 rules, see the module docstring)."""
    if isinstance(m, _CONV):
        k = math.prod(m.kernel_size)
        return out.numel() * (m.in_channels // m.groups * k + (1 if m.bias is not None else 0))
    if isinstance(m, _BN):
        return 2 * inp.numel()
    if isinstance(m, _ACT1):
        return inp.numel()
    if isinstance(m, _AVG):
        return out.numel()
    if isinstance(m, _ADAVG):
        kern = math.prod(i // o for i, o in zip(inp.shape[2:], out.shape[2:], strict=True))
        return (kern + 1) * out.numel()
    if isinstance(m, nn.Linear):
        return m.in_features * out.numel()
    if isinstance(m, nn.Upsample):
        if m.mode in ("linear", "bilinear", "trilinear", "bicubic"):
            return 11 * out.numel()
        return 0
    return 0


def count_macs(
    model: nn.Module, x: torch.Tensor, forward_kwargs: dict[str, Any] | None = None
) -> int:
    """Run ``model(x, **forward_kwargs)`` once under no_grad with hooks; return the summed MACs."""
    total = [0]

    def hook(m: nn.Module, args: tuple, out: Any) -> None:
        i, o = _first(args), _first(out)
        if i is not None and o is not None:
            total[0] += module_macs(m, i, o)

    handles = [
        m.register_forward_hook(hook) for m in model.modules() if next(m.children(), None) is None
    ]
    try:
        with torch.no_grad():
            model(x, **(forward_kwargs or {}))
    finally:
        for h in handles:
            h.remove()
    return total[0]


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_cost(
    model: nn.Module,
    size: tuple[int, int] = (1024, 512),
    *,
    device: str | torch.device = "meta",
    paper_convention: bool = True,
    forward_kwargs: dict[str, Any] | None = None,
) -> dict[str, int]:
    """Params, MACs (thop 0.0.31 convention) and FLOPs (= 2 MACs) of one 1 x 3 x H x W forward.

    size: (W, H).  device: 'meta' (default: fast, shape-only, on a deep copy) or a real device (the
    model is copied there too; the caller's model is never modified).  paper_convention: merge the
    model's ``paper_cost_kwargs`` (Table 4's per-stage counting for the recursive ours nets) into
    ``forward_kwargs``.  The copy runs in eval mode (BatchNorm counted as at inference).
    """
    w, h = size
    kw = dict(getattr(model, "paper_cost_kwargs", {})) if paper_convention else {}
    kw.update(forward_kwargs or {})
    params = count_params(model)
    net = copy.deepcopy(model).to(device).eval()
    x = torch.zeros(1, 3, h, w, device=device)
    macs = count_macs(net, x, kw)
    return {"params": params, "macs": macs, "flops": 2 * macs}


def table4_rows(
    models: dict[str, nn.Module] | None = None, size: tuple[int, int] = (1024, 512)
) -> list[dict[str, Any]]:
    """Our counts next to Table 4 for {name: model} (default: build every TABLE4 model)."""
    if models is None:
        from .models import build

        models = {name: build(name) for name in TABLE4}
    rows = []
    for name, model in models.items():
        c = count_cost(model, size)
        paper = TABLE4.get(name)
        row = {"model": name, "params": c["params"], "gmacs": c["macs"] / 1e9}
        row["gflops"] = 2 * row["gmacs"]
        if paper:
            row["paper_gmacs"] = paper["gmacs"]
            row["paper_mparams"] = paper["mparams"]
            row["ratio"] = row["gmacs"] / paper["gmacs"]
        rows.append(row)
    return rows


def format_table4(
    rows: list[dict[str, Any]] | None = None, size: tuple[int, int] = (1024, 512)
) -> str:
    """Markdown of :func:`table4_rows` (counted at ``size``): params, GMACs, GFLOPs beside the
    paper's Table 4 and the ratio ours / paper (``enhance cost`` and the paper's table4)."""
    if rows is None:
        rows = table4_rows(size=size)
    note = (
        ""
        if tuple(size) == (1024, 512)
        else " Table 4 is at 1024 x 512: ratios only compare there."
    )
    lines = [
        f"Cost at 1 x 3 x {size[1]} x {size[0]} (thop 0.0.31 convention: conv MACs + bias, "
        "2 per BatchNorm element; ours71/ours33 per single recursive stage, PReNet with its 6 "
        "iterations, RESCAN its 4 stages). Table 4's 'FLOPs (G)' are these MACs; "
        "GFLOPs = 2 x GMACs." + note,
        "",
        "| model | params | Table 4 params (M) | GMACs | Table 4 G | ratio | GFLOPs |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        pp = f"{r['paper_mparams']:.2f}" if "paper_mparams" in r else "-"
        pg = f"{r['paper_gmacs']:.2f}" if "paper_gmacs" in r else "-"
        ratio = f"{r['ratio']:.3f}" if "ratio" in r else "-"
        lines.append(
            f"| {r['model']} | {r['params']:,} | {pp} | {r['gmacs']:.2f} | {pg} | {ratio} | "
            f"{r['gflops']:.2f} |"
        )
    return "\n".join(lines) + "\n"

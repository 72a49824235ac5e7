"""Inference form of a trained enhancer: BatchNorm folded into its convolution, and each
convolution fused with the activation that follows it.

``deploy(model)`` returns a copy in eval mode in which every ``Conv2d [-> BatchNorm2d] [-> ReLU |
Sigmoid | Tanh]`` run inside an ``nn.Sequential`` is one :class:`FusedConv2d`.  The folded weights
are exact algebra (w' = w g / sqrt(v + eps), b' = (b - m) g / sqrt(v + eps) + beta, computed in
float64); on the CPU the fused module calls oneDNN's convolution with the activation as a
post-op (``torch.ops.mkldnn._convolution_pointwise``, the kernel PyTorch's own compiler emits), so
neither the BatchNorm pass nor a separate activation pass touches memory.  Elsewhere (CUDA, or a
PyTorch build without oneDNN) it runs ``F.conv2d`` and the activation.  Under CPU autocast it
computes in the autocast dtype (bfloat16 on CPUs with AMX) with weights cast once and cached.

The result is an inference-only module (no gradients through the cached low-precision weights
are intended) and stays equal to the eval-mode model within rounding: float32 max |diff| ~1e-6
on images in [0, 1] (``tests/test_fuse.py``).
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn
from torch.nn import functional as F

ACTIVATIONS: dict[type, str] = {nn.ReLU: "relu", nn.Sigmoid: "sigmoid", nn.Tanh: "tanh"}
_EAGER = {"relu": torch.relu, "sigmoid": torch.sigmoid, "tanh": torch.tanh, "none": lambda x: x}


def folded_conv_params(conv: nn.Conv2d, bn: nn.BatchNorm2d | None) -> tuple[Tensor, Tensor]:
    """(weight, bias) of ``bn(conv(x))`` as one convolution, BatchNorm in eval mode (float64
    algebra, returned in the conv's dtype)."""
    w = conv.weight.detach().double()
    b = (
        conv.bias.detach().double()
        if conv.bias is not None
        else torch.zeros(w.shape[0], dtype=torch.float64, device=w.device)
    )
    if bn is not None:
        scale = bn.weight.detach().double() / torch.sqrt(bn.running_var.double() + bn.eps)
        w = w * scale.view(-1, 1, 1, 1)
        b = (b - bn.running_mean.double()) * scale + bn.bias.detach().double()
    return w.to(conv.weight.dtype), b.to(conv.weight.dtype)


def _has_pointwise_op() -> bool:
    try:
        return hasattr(torch.ops.mkldnn, "_convolution_pointwise")
    except (AttributeError, RuntimeError):  # a build without the oneDNN ops
        return False


def _has_onednn_bf16() -> bool:
    """oneDNN's bf16 convolution runs on this CPU (it needs AVX512-BW/VL/DQ or AVX-NE-CONVERT:
    on an AVX2-only CPU it raises, and the fused modules fall back to eager ops)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


_POINTWISE = _has_pointwise_op()
_ONEDNN_BF16 = _has_onednn_bf16()


def _onednn_ok(x: Tensor) -> bool:
    """oneDNN's fused convolution applies: a CPU tensor in float32 (or bfloat16 where the CPU
    supports oneDNN's bf16 path), a build that has the op."""
    return (
        _POINTWISE
        and x.device.type == "cpu"
        and (x.dtype == torch.float32 or (x.dtype == torch.bfloat16 and _ONEDNN_BF16))
        and torch.backends.mkldnn.is_available()
    )


def _cpu_autocast(x: Tensor) -> Tensor:
    """``x`` in CPU autocast's dtype where it is on (the fused ops are not autocast themselves)."""
    if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        return x.to(torch.get_autocast_dtype("cpu"))
    return x


class FusedConv2d(nn.Module):
    """A convolution with folded BatchNorm and a fused activation ('relu' | 'sigmoid' | 'tanh' |
    'none')."""

    def __init__(self, conv: nn.Conv2d, bn: nn.BatchNorm2d | None = None, act: str = "none"):
        super().__init__()
        if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            raise ValueError("FusedConv2d needs numeric zero padding")
        w, b = folded_conv_params(conv, bn)
        self.weight = nn.Parameter(w, requires_grad=False)
        self.bias = nn.Parameter(b, requires_grad=False)
        self.stride, self.padding = list(conv.stride), list(conv.padding)
        self.dilation, self.groups = list(conv.dilation), conv.groups
        self.act = act
        self._cast: dict[tuple, tuple[Tensor, Tensor]] = {}

    def _params(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        if dtype == self.weight.dtype:
            return self.weight, self.bias
        key = (dtype, self.weight.device)
        if key not in self._cast:
            self._cast[key] = (self.weight.to(dtype), self.bias.to(dtype))
        return self._cast[key]

    def forward(self, x: Tensor) -> Tensor:
        x = _cpu_autocast(x)
        w, b = self._params(x.dtype)
        if _onednn_ok(x):
            return torch.ops.mkldnn._convolution_pointwise(
                x, w, b, self.padding, self.stride, self.dilation, self.groups, self.act, [], ""
            )
        y = F.conv2d(x, w, b, self.stride, self.padding, self.dilation, self.groups)
        return _EAGER[self.act](y)

    def extra_repr(self) -> str:
        o, i, kh, kw = self.weight.shape
        return f"{i * self.groups}, {o}, kernel=({kh}, {kw}), groups={self.groups}, act={self.act}"


class ConcatConv2d(nn.Module):
    """A fused 1x1 convolution over the channel concatenation of several maps, taking the list of
    maps: ``forward([a, b, ...]) == act(conv(cat([a, b, ...], 1)))``.

    A channel concat in channels_last memory is a strided interleave that costs about as much as
    the convolution itself, so where it is cheaper the convolution is split by input part and the
    partial sums are chained through oneDNN's fused ``add`` post-op (``W [a; b] = W_a a + W_b b``),
    never materialising the concat.  Cost model in channel passes over the image: concat + conv
    reads and writes every input channel twice more than the split, the split reads and writes its
    running sum once per extra part; the cheaper one is chosen at build time.
    """

    takes_parts = True

    def __init__(
        self, conv: nn.Conv2d, bn: nn.BatchNorm2d | None, act: str, part_channels: list[int]
    ):
        super().__init__()
        if conv.kernel_size != (1, 1) or conv.groups != 1 or sum(part_channels) != conv.in_channels:
            raise ValueError("ConcatConv2d needs a dense 1x1 convolution over all the parts")
        self.full = FusedConv2d(conv, bn, act)
        cout = conv.out_channels
        self.split = len(part_channels) > 1 and 2 * (len(part_channels) - 1) * cout < 2 * sum(
            part_channels
        )
        self.part_channels = list(part_channels)

    def forward(self, xs: list[Tensor]) -> Tensor:
        xs = [_cpu_autocast(x) for x in xs]
        if not (self.split and _onednn_ok(xs[0])):
            return self.full(xs[0] if len(xs) == 1 else torch.cat(xs, 1))
        w, b = self.full._params(xs[0].dtype)
        parts = [p.contiguous() for p in torch.split(w, self.part_channels, 1)]
        conv = torch.ops.mkldnn._convolution_pointwise
        zero, one = [0, 0], [1, 1]
        t = conv(xs[0], parts[0], b, zero, one, one, 1, "none", [], "")
        last = len(xs) - 1
        for k in range(1, len(xs)):
            act = self.full.act if k == last and self.full.act != "none" else None
            t = conv.binary(xs[k], t, parts[k], None, zero, one, one, 1, "add", None, act, [], None)
        return t


def _match(mods: list[nn.Module], i: int) -> tuple[nn.BatchNorm2d | None, str, int] | None:
    """At ``mods[i]``: a zero-padded Conv2d, then an optional BatchNorm2d with running statistics,
    then an optional activation.  (bn, activation name, index after the run), or None."""
    if not (isinstance(mods[i], nn.Conv2d) and mods[i].padding_mode == "zeros"):
        return None
    j, bn, act = i + 1, None, "none"
    if j < len(mods) and isinstance(mods[j], nn.BatchNorm2d) and mods[j].track_running_stats:
        bn, j = mods[j], j + 1
    if j < len(mods) and type(mods[j]) in ACTIVATIONS:
        act, j = ACTIVATIONS[type(mods[j])], j + 1
    return bn, act, j


def _fuse_sequential(seq: nn.Sequential) -> None:
    """Replace every conv [-> BN] [-> activation] run of ``seq`` by one FusedConv2d (in place)."""
    mods, names = list(seq.children()), list(seq._modules)
    i = 0
    while i < len(mods):
        run = _match(mods, i)
        if run is None:
            i += 1
            continue
        bn, act, j = run
        if bn is not None or act != "none":
            seq._modules[names[i]] = FusedConv2d(mods[i], bn, act)
            for k in range(i + 1, j):
                seq._modules[names[k]] = nn.Identity()
        i = j


def deploy(model: nn.Module) -> nn.Module:
    """An eval-mode copy of ``model`` with BatchNorm folded and activations fused (see module
    docstring).  Parameters of the copy do not require gradients."""
    out = copy.deepcopy(model).eval()
    sites = getattr(out, "concat_sites", None)
    for parent, name, parts, receiver in list(sites()) if sites else []:
        seq = parent._modules[name]
        mods = list(seq.children()) if isinstance(seq, nn.Sequential) else []
        run = _match(mods, 0) if mods else None
        if run is None or run[2] != len(mods):  # not exactly conv [-> BN] [-> activation]
            continue
        conv, (bn, act, _) = mods[0], run
        if conv.kernel_size != (1, 1) or conv.groups != 1:
            continue
        parent._modules[name] = ConcatConv2d(conv, bn, act, parts)
        if receiver is not None:
            receiver.takes_parts = True
    for m in list(out.modules()):
        if isinstance(m, nn.Sequential):
            _fuse_sequential(m)
    for p in out.parameters():
        p.requires_grad_(False)
    return out


def count_fused(model: nn.Module) -> int:
    """Number of FusedConv2d modules in ``model``."""
    return sum(isinstance(m, FusedConv2d) for m in model.modules())

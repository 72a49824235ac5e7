"""Dense 1x1 convolutions as matrix products over channels_last rows, written into a given output.

The row-streamed forward (``enhance.inference.stream``) keeps each layer's recent rows in a line
buffer.  On
channels_last memory a 1x1 convolution is a matrix product: the (rows x width, C_in) pixels times
the (C_in, C_out) weights.  Run as ``torch.addmm(..., out=)``, it writes its strip straight into
the line buffer its consumer reads, and its input may come in pieces: by channel part (the concat
of a harmonic layer's links, :class:`enhance.inference.fuse.ConcatConv2d`) and by row range (the
chunks of
a line buffer).  Each piece adds its partial product into the rows it covers,
``W [a; b] = W_a a + W_b b``, so neither a channel concat nor a row concat is materialised.
Before this, those copies (``aten::cat``) took 18-22% of the streamed ours nets' time.

Float32 on the CPU only (elsewhere the caller runs the module itself): the BLAS product sums in
another order than oneDNN's convolution, so results agree to float rounding, not bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from enhance.inference.fuse import ConcatConv2d, FusedConv2d

# in-place activations of FusedConv2d's names
_ACT = {
    "none": lambda t: t,
    "relu": torch.relu_,
    "sigmoid": torch.sigmoid_,
    "tanh": torch.tanh_,
}


@dataclass
class RowGemm:
    """``act(sum_i x_i @ weights[i] + bias)`` over channels_last pixels: ``weights[i]`` is the
    (C_i, C_out) block of input part ``i``."""

    weights: list[Tensor]
    bias: Tensor
    act: str

    @property
    def cout(self) -> int:
        return self.bias.shape[0]


def row_gemm_of(m: nn.Module) -> RowGemm | None:
    """The matrix form of ``m``, or None where it has none: a dense, stride-1, unpadded 1x1
    convolution (``FusedConv2d``, ``ConcatConv2d``, ``nn.Conv2d``) with float32 CPU weights."""
    parts: list[int] | None = None
    if isinstance(m, ConcatConv2d):
        m, parts = m.full, m.part_channels
    if isinstance(m, FusedConv2d):
        w, b, act = m.weight, m.bias, m.act
        geometry = (tuple(m.stride), tuple(m.padding), tuple(m.dilation), m.groups)
    elif isinstance(m, nn.Conv2d):
        w, b, act = m.weight, m.bias, "none"
        geometry = (m.stride, m.padding, m.dilation, m.groups)
        if m.padding_mode != "zeros":
            return None
    else:
        return None
    if geometry != ((1, 1), (0, 0), (1, 1), 1) or tuple(w.shape[2:]) != (1, 1):
        return None
    if act not in _ACT or w.dtype != torch.float32 or w.device.type != "cpu":
        return None
    cout, cin = w.shape[:2]
    mat = w.detach().reshape(cout, cin)
    blocks = torch.split(mat, parts or [cin], 1)
    bias = b.detach() if b is not None else mat.new_zeros(cout)
    return RowGemm([blk.t().contiguous() for blk in blocks], bias.contiguous(), act)


def applies(x: Tensor) -> bool:
    """The matrix form runs for frames like ``x``: float32 on the CPU, autocast off."""
    return (
        x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")
    )


def _pixels(t: Tensor) -> Tensor:
    """A C x H x W map as its (H x W, C) pixel matrix: a view where it is channels_last-dense."""
    return t.permute(1, 2, 0).reshape(-1, t.shape[0])


def run_into(g: RowGemm, out: Tensor, parts: list[list[tuple[int, Tensor]]], first: int) -> None:
    """Write ``g`` over frame rows ``[first, first + k)`` into ``out`` (N x C_out x k x W, each
    batch element channels_last-dense, e.g. rows of a line buffer).  ``parts[i]``: the pieces of
    input part ``i`` that cover those rows, as (first frame row, N x C_i x r x W)."""
    width = out.shape[3]
    for n in range(out.shape[0]):
        o = out[n].permute(1, 2, 0)
        if not o.is_contiguous():
            raise ValueError("run_into needs each batch element of `out` channels_last-dense")
        dst = o.view(-1, g.cout)
        for i, (w, pieces) in enumerate(zip(g.weights, parts, strict=True)):
            for r0, t in pieces:
                rows = dst[(r0 - first) * width : (r0 - first + t.shape[2]) * width]
                if i == 0:
                    torch.addmm(g.bias, _pixels(t[n]), w, out=rows)
                else:
                    rows.addmm_(_pixels(t[n]), w)
    _ACT[g.act](out)

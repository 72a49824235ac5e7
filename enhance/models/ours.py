"""The paper's recursive HarDNet-style enhancer (Lee et al., Table 1, section III-B).

Registered as ``ours71`` and ``ours33``.

Structure (Table 1).  Three recursive stages with shared weights (PReNet style): x^0 = the bad
image, stage t reads concat(bad, x^{t-1}) (6 ch) and outputs x^t (3 ch).  One stage:

    Conv1 3x3 6 -> 32
    for each HBlock b:
        y = HBlock_b(h)                       harmonic dense block on 32 ch
        h = h + Conv1x1(concat(h, y)) -> 32   Conv2, 4, 6, 8, 10, then the Add
        h = Conv3x3(h) 32 -> 32               Conv3, 5, 7, 9 (not after the last block)
    Conv11 3x3 32 -> 3                        the stage output (no BN / ReLU)

Every conv but Conv11 is bias-free and followed by BatchNorm + ReLU.  ``features`` (f_en_last, for
the FIE loss) is the last Add, the 32-ch map right before Conv11, of the final stage.
71-layer: HBlocks of 8, 16, 16, 16, 4 layers, growth k = 14, 16, 20, 20, 40; 33-layer: 8, 16, 2 with
k = 14, 16, 40 (the only power-of-two split giving 33).  HarDNet counts non-depthwise convs:
1 + (8+16+16+16+4) + 5 + 4 + 1 = 71 and 1 + (8+16+2) + 3 + 2 + 1 = 33.

HBlock (HarDNet, Chao et al. ICCV 2019).  Layer l (1-based; layer 0 = the block input) reads
concat(layers l - 2^i for every 2^i dividing l); its width is k * 1.6^n, n the largest such i,
rounded to even as int(int(x + 1) / 2) * 2.  E.g. k = 14, 8 layers: 14, 22, 14, 36, 14, 22, 14, 58.
Maps no later layer reads are freed during the forward (HarDNet's low-memory point).

Chosen reading (the defaults): the one closest to Table 4 that keeps 71 / 33 layers.

* Each harmonic layer is HarDNet's depthwise-separable CombConv: 1x1 conv (cin -> w) + BN + ReLU,
  then a depthwise 3x3 conv + BN + ReLU.  (HarDNet's depthwise layer has no ReLU; the paper puts
  BN + ReLU after every conv.  ReLU changes neither parameters nor MACs.)
* The block output is the last layer alone at its harmonic width (58, 104, 132, 132, 102 for
  ours71; 58, 104, 64 for ours33), so Conv2/4/... read 32 + that width, not the 64 of Table 1.

Readings tried, per stage at 1 x 3 x 512 x 1024, thop-0.0.31 MACs.  Here MACs = params x pixels
exactly (all layers at full resolution; BN: 2 MACs per element, 2 params per channel), so Table 4
implies 278.8 k / 108.8 k per-pixel cost.  Ratio = ours / Table 4; L = non-depthwise convs.

  reading                                   ours71: params  GMAC  ratio | ours33: params GMAC  ratio
  Table 4                                          0.28 M  146.16       |        0.11 M 57.02
  * DW-sep, out = last (harmonic width)           304,105  159.44 1.091 |      104,231 54.65 0.958
    DW-sep, out = last -> 1x1 -> 32 (L 76/36)     309,545  162.29 1.110 |      107,495 56.36 0.988
    DW-sep, last width 32, out = last             218,761  114.69 0.785 |       80,413 42.16 0.739
    DW-sep, last 32, out = odd + last             237,449  124.49 0.852 |       87,581 45.92 0.805
    DW-sep, last 32, odd + last -> 1x1 -> 32      242,889  127.34 0.871 |       90,845 47.63 0.835
    DW-sep, harmonic width, odd + last            322,793  169.24 1.158 |      111,399 58.41 1.024
    DW-sep, harmonic, odd + last -> 1x1 -> 32     328,233  172.09 1.177 |      114,663 60.12 1.054
    DW-sep + HarDNet bottleneck 1x1 before
      every 4th layer (sqrt(cin/cout) cout ch),
      last 32, out = last (L 86/39) (*)           340,521  178.53 1.221 |      115,457 60.53 1.062
    DW 3x3 first then 1x1, last 32,
      odd + last -> 1x1 -> 32 (L 76/36) (*)       268,739  140.90 0.964 |      100,019 52.44 0.920
    full 3x3 conv, last 32, out = last          1,363,047  714.63 4.889 |      428,527 224.7 3.940
    full 3x3 conv, harmonic width, out = last   1,994,615 1045.75 7.155 |      594,659 311.8 5.468

(*) computed with a script, not built here.  None of these has a 32-ch HBlock output (Table 1's
64-ch concat), 71 / 33 layers and both nets within 10% of Table 4: giving the last layer 32 ch (the
paper's "we set the 32 channels in the last layer of each block") leaves the nets 21-26% short; a
1x1 transition to 32 adds a conv per block (76 / 36 layers) and puts ours71 at +11%.  The built
alternatives are keyword arguments: ``last_width=32`` (Table 1's 64-ch concat), ``transition=True``,
``block_output="odd_last"``, ``layer="conv3x3"``.

Table 4 counts one stage (the three stages cost 3x); ``paper_cost_kwargs`` tells ``enhance.cost``.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import MappingProxyType

import torch
from torch import Tensor, nn

from .common import EnhanceOutput
from .registry import register


def harmonic_links(layer: int) -> list[int]:
    """Indices of the earlier layers that layer ``layer`` (1-based; 0 = block input) reads."""
    if layer == 0:
        return []
    links, i = [], 0
    while layer % (2**i) == 0 and 2**i <= layer:
        links.append(layer - 2**i)
        i += 1
    return links


def harmonic_width(layer: int, growth: int, grmul: float = 1.6) -> int:
    """HarDNet's width k * m^n (n = largest i with 2^i | layer), rounded to even as in HarDNet."""
    n = len(harmonic_links(layer)) - 1
    w = growth * grmul**n
    return int(int(w + 1) / 2) * 2


def conv_bn_relu(cin: int, cout: int, kernel: int = 3, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, padding=kernel // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class HarmonicLayer(nn.Sequential):
    """One HBlock layer: 'dwsep' = 1x1 conv-BN-ReLU + depthwise 3x3 conv-BN-ReLU;
    'conv3x3' = a single 3x3 conv-BN-ReLU."""

    def __init__(self, cin: int, cout: int, layer: str = "dwsep"):
        if layer == "dwsep":
            super().__init__(conv_bn_relu(cin, cout, 1), conv_bn_relu(cout, cout, 3, groups=cout))
        elif layer == "conv3x3":
            super().__init__(conv_bn_relu(cin, cout, 3))
        else:
            raise ValueError(f"unknown harmonic layer type {layer!r}")


class HBlock(nn.Module):
    """Harmonic dense block.

    block_output: 'last' (the last layer) or 'odd_last' (concat of the odd layers and the last,
        HarDNet's).
    last_width: force the last layer's width (None = harmonic width).
    transition: append a 1x1 conv-BN-ReLU from the block output to ``in_channels``.
    """

    def __init__(
        self,
        in_channels: int,
        n_layers: int,
        growth: int,
        grmul: float = 1.6,
        layer: str = "dwsep",
        block_output: str = "last",
        last_width: int | None = None,
        transition: bool = False,
    ):
        super().__init__()
        if block_output not in ("last", "odd_last"):
            raise ValueError(f"unknown block_output {block_output!r}")
        self.links = [harmonic_links(i) for i in range(n_layers + 1)]
        widths = [in_channels] + [harmonic_width(i, growth, grmul) for i in range(1, n_layers + 1)]
        if last_width is not None:
            widths[-1] = last_width
        self.widths = widths
        self.layers = nn.ModuleList(
            HarmonicLayer(sum(widths[j] for j in self.links[i]), widths[i], layer)
            for i in range(1, n_layers + 1)
        )
        if block_output == "last":
            self.keep = [n_layers]
        else:
            self.keep = [i for i in range(1, n_layers + 1) if i % 2 == 1 or i == n_layers]
        cout = sum(widths[i] for i in self.keep)
        self.transition = conv_bn_relu(cout, in_channels, 1) if transition else None
        self.out_channels = in_channels if transition else cout
        # last layer index reading each output (to free maps early: HarDNet's low-memory point)
        last_use = {}
        for i in range(1, n_layers + 1):
            for j in self.links[i]:
                last_use[j] = i
        self._last_use = last_use

    def forward(self, x: Tensor) -> Tensor:
        n = len(self.layers)
        feats: list[Tensor | None] = [x] + [None] * n
        for i, layer in enumerate(self.layers, start=1):
            ins = [feats[j] for j in self.links[i]]
            feats[i] = layer(ins[0] if len(ins) == 1 else torch.cat(ins, 1))
            for j in self.links[i]:
                if self._last_use[j] == i and j not in self.keep:
                    feats[j] = None
        out = (
            feats[self.keep[0]]
            if len(self.keep) == 1
            else torch.cat([feats[i] for i in self.keep], 1)
        )
        return out if self.transition is None else self.transition(out)


class EnhanceStage(nn.Module):
    """One recursive stage of Table 1: 6 ch -> 3 ch; returns (output, f_en_last)."""

    def __init__(
        self,
        n_layers: Sequence[int],
        growth: Sequence[int],
        channels: int = 32,
        in_channels: int = 6,
        out_channels: int = 3,
        **block_kw,
    ):
        super().__init__()
        if len(n_layers) != len(growth):
            raise ValueError("n_layers and growth must have the same length")
        c = channels
        self.conv1 = conv_bn_relu(in_channels, c, 3)
        self.blocks = nn.ModuleList(
            HBlock(c, n, k, **block_kw) for n, k in zip(n_layers, growth, strict=True)
        )
        self.fuse = nn.ModuleList(conv_bn_relu(c + b.out_channels, c, 1) for b in self.blocks)
        self.mids = nn.ModuleList(conv_bn_relu(c, c, 3) for _ in range(len(self.blocks) - 1))
        self.head = nn.Conv2d(c, out_channels, 3, padding=1)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        h = self.conv1(x)
        for i, block in enumerate(self.blocks):
            h = h + self.fuse[i](torch.cat((h, block(h)), 1))
            if i < len(self.mids):
                h = self.mids[i](h)
        return self.head(h), h


class OursNet(nn.Module):
    """Recursive enhancer: ``forward(x)`` -> final estimate; ``return_all=True`` -> stage outputs.

    ``forward_features(x)`` returns ``EnhanceOutput(image, stage_outputs, features)``, ``features``
    being f_en_last of the final stage.  ``stages`` overrides the number of recursive stages (the
    weights are shared, so any count works; Table 4's cost uses 1).  ``residual=True`` adds the bad
    image to each stage output (PReNet does; Table 1 does not, so it is off by default).
    """

    paper_cost_kwargs = MappingProxyType({"stages": 1})  # read-only

    def __init__(
        self,
        n_layers: Sequence[int] = (8, 16, 16, 16, 4),
        growth: Sequence[int] = (14, 16, 20, 20, 40),
        stages: int = 3,
        channels: int = 32,
        grmul: float = 1.6,
        layer: str = "dwsep",
        block_output: str = "last",
        last_width: int | None = None,
        transition: bool = False,
        residual: bool = False,
    ):
        super().__init__()
        self.stages = stages
        self.residual = residual
        self.stage = EnhanceStage(
            n_layers,
            growth,
            channels,
            grmul=grmul,
            layer=layer,
            block_output=block_output,
            last_width=last_width,
            transition=transition,
        )

    def forward_features(self, bad: Tensor, stages: int | None = None) -> EnhanceOutput:
        x = bad
        outs: list[Tensor] = []
        feat = bad
        for _ in range(self.stages if stages is None else stages):
            x, feat = self.stage(torch.cat((bad, x), 1))
            if self.residual:
                x = x + bad
            outs.append(x)
        return EnhanceOutput(outs[-1], outs, feat)

    def forward(self, x: Tensor, return_all: bool = False, stages: int | None = None):
        out = self.forward_features(x, stages=stages)
        return out.stage_outputs if return_all else out.image


@register("ours71")
def ours71(**kw) -> OursNet:
    """71-layer version: 5 HBlocks (8, 16, 16, 16, 4 layers; k = 14, 16, 20, 20, 40)."""
    kw.setdefault("n_layers", (8, 16, 16, 16, 4))
    kw.setdefault("growth", (14, 16, 20, 20, 40))
    return OursNet(**kw)


@register("ours33")
def ours33(**kw) -> OursNet:
    """33-layer version: 3 HBlocks (8, 16, 2 layers; k = 14, 16, 40)."""
    kw.setdefault("n_layers", (8, 16, 2))
    kw.setdefault("growth", (14, 16, 40))
    return OursNet(**kw)

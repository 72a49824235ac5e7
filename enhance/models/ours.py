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
  then a depthwise 3x3 conv + BN, without a ReLU as in HarDNet (``dw_relu=True`` adds one: the
  paper puts BN + ReLU after every conv; a ReLU changes neither parameters nor MACs).  Why not
  the paper's ReLU there: every ReLU followed by a BatchNorm multiplies the relative size of a
  perturbation by about sqrt(pi / (pi - 1)) = 1.21 (the BN removes the ReLU output's mean, Yang
  et al. 2019, "A mean field theory of batch normalization"), and a 16-layer HBlock chains 32 of
  them with two ReLUs per layer, so ours71's output reacted to its early layers, and to float32
  rounding, ~1e6-1e7 times more strongly than to its input: Adam's steps of ~lr per weight then
  move the output erratically.  Measured (ours71, 512 x 256 demo shards, 8 x 64^2 crops, Adam
  1e-4, bf16, 60 steps; PSNR / SSIM on 4 held-out frames, input 14.51 / 0.834): with the
  depthwise ReLU 14.99 / 0.836 and a float32-vs-float64 output difference of 2.9e-2; without it
  17.97 / 0.847 and 5.2e-3.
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

Output parametrisation (``residual``, ``head_scale``; no layer is added, so parameters and MACs
are unchanged).

* ``residual="previous"`` (the default; ``True`` also means it): every stage predicts a correction
  to its own input estimate, x^t = x^{t-1} + s Conv11(h) with s = ``head_scale`` = 0.1, and
  Conv11's weight and bias start at zero, so the untrained network is exactly the identity
  (x^3 = the bad image) and training starts from the input's score.
* ``residual="input"``: PReNet's form, x^t = bad + s Conv11(h) (also zero-initialised).
* ``residual="none"`` (``False``): Table 1 read strictly, x^t = Conv11(h) with PyTorch's default
  init (``head_scale`` is not applied).

Why the default is not the strict reading.  Every Conv11 input channel is a BatchNorm + ReLU map
(unit scale by construction), so at PyTorch's default init Conv11 emits noise of std ~0.5 on
images in [0, 1] (measured: every stage's output std 0.50-0.53 at crop 64), i.e. a Charbonnier
loss of ~0.48 against the identity's ~0.15.  Adam moves each weight by about ``lr`` = 1e-4 per
step and Conv11's weights are ~0.03, so removing that noise takes hundreds of steps, while the
recursion feeds it to the next stage; the loss stayed at 0.44-0.51 for 150 steps.  With the
correction form and a zero head the first step already starts at the identity's loss.

Why ``head_scale`` = 0.1.  For the same reason the other way round: Adam moves each of Conv11's
32 x 9 weights per output channel by ~``lr`` per step whatever the gradient's size, so one step
can move the output by up to lr x 288 x |h| ~ 0.03 (8 of 255 levels) in a structured pattern,
three times over through the recursion.  Scaling the correction by 0.1 (the same as a 10x smaller
lr for Conv11 alone, like LayerScale's small residual gain) keeps each step near one level.
Measured on 512 x 256 demo shards (ours33, 64 x 64 crops, batch 8, Adam 1e-4, bf16), PSNR / SSIM on
4 held-out full frames after 120 steps, input 14.51 / 0.834: "previous" 18.25 / 0.828 with
s = 0.1 against 17.10 / 0.64 (another frame set, same trend) with s = 1, whose outputs showed
colour casts and speckle; "input" 16.62 / 0.810 with s = 0.1 at lr 3e-4.  The recursion and
the 6-channel stage input of Table 1 are kept.
"""

from __future__ import annotations

import inspect
from collections.abc import Iterator, Sequence
from functools import partial
from types import MappingProxyType

import torch
import torch.utils.checkpoint
from torch import Tensor, nn

from .common import EnhanceOutput
from .registry import ModelInfo, register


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


def apply_to_parts(module: nn.Module, parts: list[Tensor]) -> Tensor:
    """``module(torch.cat(parts, 1))``; a module marked ``takes_parts``
    (``enhance.inference.fuse``'s
    concat-free inference layers) gets the list itself."""
    if getattr(module, "takes_parts", False):
        return module(parts)
    return module(parts[0] if len(parts) == 1 else torch.cat(parts, 1))


def batchnorms(*modules: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """Every BatchNorm inside ``modules``."""
    return [
        m
        for part in modules
        for m in part.modules()
        if isinstance(m, nn.modules.batchnorm._BatchNorm)
    ]


def checkpoint_segment(fn, *xs: Tensor, bns: list[nn.modules.batchnorm._BatchNorm]) -> Tensor:
    """``fn(*xs)`` under activation checkpointing (non-reentrant): its activations are freed and
    recomputed in backward.  The recomputation runs ``bns`` with momentum 0 and restores their
    ``num_batches_tracked``, so BatchNorm running statistics are updated once per step, exactly
    as without checkpointing (momentum 0 leaves them bit-identical: r (1 - 0) + 0 s = r).
    Segments nest: a segment recomputed inside another's recomputation runs with momentum 0."""
    calls = [0]

    def run(*inp: Tensor) -> Tensor:
        calls[0] += 1
        if calls[0] == 1:
            return fn(*inp)
        saved = [(bn, bn.momentum, bn.num_batches_tracked.clone()) for bn in bns]
        for bn in bns:
            bn.momentum = 0.0
        try:
            return fn(*inp)
        finally:
            for bn, momentum, tracked in saved:
                bn.momentum = momentum
                bn.num_batches_tracked.copy_(tracked)

    return torch.utils.checkpoint.checkpoint(run, *xs, use_reentrant=False)


class _DenseGrad(torch.autograd.Function):
    """Identity whose backward hands on a dense gradient in the input's memory format."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        ctx.channels_last = x.is_contiguous(memory_format=torch.channels_last)
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        fmt = torch.channels_last if ctx.channels_last else torch.contiguous_format
        return grad.contiguous(memory_format=fmt)


class BatchNorm2dDenseGrad(nn.BatchNorm2d):
    """BatchNorm2d whose output gradient is made dense before its backward.  Without a ReLU after
    it, the gradient reaching a BatchNorm is a channel slice of a concat's gradient (strided in
    channels_last), which sends ``native_batch_norm_backward`` down a ~4x slower path (measured:
    6.4 ms against 1.4 ms per call, ours33 training 2.27 against 1.84 s/step).  Same numbers;
    in eval mode, or without autograd, it is plain BatchNorm2d."""

    def forward(self, x: Tensor) -> Tensor:
        y = super().forward(x)
        return _DenseGrad.apply(y) if self.training and y.requires_grad else y


def conv_bn_relu(
    cin: int, cout: int, kernel: int = 3, groups: int = 1, relu: bool = True
) -> nn.Sequential:
    """Bias-free conv, BatchNorm, ReLU (``relu=False``: no ReLU)."""
    layers = [
        nn.Conv2d(cin, cout, kernel, padding=kernel // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout) if relu else BatchNorm2dDenseGrad(cout),
    ]
    return nn.Sequential(*layers, nn.ReLU(inplace=True)) if relu else nn.Sequential(*layers)


class HarmonicLayer(nn.Sequential):
    """One HBlock layer: 'dwsep' = 1x1 conv-BN-ReLU + depthwise 3x3 conv-BN[-ReLU] (``dw_relu``);
    'conv3x3' = a single 3x3 conv-BN-ReLU."""

    def __init__(self, cin: int, cout: int, layer: str = "dwsep", dw_relu: bool = False):
        if layer == "dwsep":
            super().__init__(
                conv_bn_relu(cin, cout, 1), conv_bn_relu(cout, cout, 3, groups=cout, relu=dw_relu)
            )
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
        dw_relu: bool = False,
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
            HarmonicLayer(sum(widths[j] for j in self.links[i]), widths[i], layer, dw_relu)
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
        self.checkpoint_layers = False  # set by EnhanceStage: recompute each layer in backward

    def forward(self, x: Tensor) -> Tensor:
        n = len(self.layers)
        feats: list[Tensor | None] = [x] + [None] * n
        per_layer = self.checkpoint_layers and torch.is_grad_enabled() and self.training
        for i, layer in enumerate(self.layers, start=1):
            parts = [feats[j] for j in self.links[i]]
            if per_layer:
                feats[i] = checkpoint_segment(
                    lambda *p, f=layer: apply_to_parts(f, list(p)), *parts, bns=batchnorms(layer)
                )
            else:
                feats[i] = apply_to_parts(layer, parts)
            for j in self.links[i]:
                if self._last_use[j] == i and j not in self.keep:
                    feats[j] = None
        out = (
            feats[self.keep[0]]
            if len(self.keep) == 1
            else torch.cat([feats[i] for i in self.keep], 1)
        )
        return out if self.transition is None else self.transition(out)

    def concat_sites(self) -> Iterator[tuple[nn.Module, str, list[int], nn.Module | None]]:
        """(parent, name, part channels, receiver) for each layer reading a channel concat:
        ``parent.<name>`` is the conv-BN-ReLU that reads it, ``receiver`` gets the parts (None:
        ``parent.<name>`` itself)."""
        for i, layer in enumerate(self.layers, start=1):
            yield layer, "0", [self.widths[j] for j in self.links[i]], layer


class EnhanceStage(nn.Module):
    """One recursive stage of Table 1: 6 ch -> 3 ch; returns (output, f_en_last).

    zero_head: start Conv11 (the 3-ch output conv) at zero weight and bias.
    head_scale: multiply Conv11's output by this (see the module docstring).
    grad_checkpoint: in training, keep only each block's input and recompute the block (HBlock,
        its fuse conv and the following 3x3) during backward (``checkpoint_segment``)."""

    def __init__(
        self,
        n_layers: Sequence[int],
        growth: Sequence[int],
        channels: int = 32,
        in_channels: int = 6,
        out_channels: int = 3,
        zero_head: bool = False,
        head_scale: float = 1.0,
        grad_checkpoint: bool = False,
        **block_kw,
    ):
        super().__init__()
        if len(n_layers) != len(growth):
            raise ValueError("n_layers and growth must have the same length")
        c = self.channels = channels
        self.conv1 = conv_bn_relu(in_channels, c, 3)
        self.blocks = nn.ModuleList(
            HBlock(c, n, k, **block_kw) for n, k in zip(n_layers, growth, strict=True)
        )
        self.fuse = nn.ModuleList(conv_bn_relu(c + b.out_channels, c, 1) for b in self.blocks)
        self.mids = nn.ModuleList(conv_bn_relu(c, c, 3) for _ in range(len(self.blocks) - 1))
        self.head = nn.Conv2d(c, out_channels, 3, padding=1)
        if zero_head:
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)
        self.grad_checkpoint = grad_checkpoint
        self.head_scale = head_scale

    def _block_parts(self, i: int) -> list[nn.Module]:
        """Block ``i``'s modules: the HBlock, its fuse conv and the 3x3 after it (if any)."""
        return [self.blocks[i], self.fuse[i], *self.mids[i : i + 1]]

    def _block_step(self, i: int, h: Tensor) -> Tensor:
        h = h + apply_to_parts(self.fuse[i], [h, self.blocks[i](h)])
        return self.mids[i](h) if i < len(self.mids) else h

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        h = self.conv1(x)
        for i in range(len(self.blocks)):
            if self.grad_checkpoint and torch.is_grad_enabled() and self.training:
                bns = batchnorms(*self._block_parts(i))
                h = checkpoint_segment(partial(self._block_step, i), h, bns=bns)
            else:
                h = self._block_step(i, h)
        y = self.head(h)
        return (y if self.head_scale == 1.0 else y * self.head_scale), h

    def concat_sites(self) -> Iterator[tuple[nn.Module, str, list[int], nn.Module | None]]:
        """See ``HBlock.concat_sites``; here also each block's 1x1 fuse conv (reads [h, block])."""
        for i, block in enumerate(self.blocks):
            yield from block.concat_sites()
            yield self.fuse, str(i), [self.channels, block.out_channels], None


class OursNet(nn.Module):
    """Recursive enhancer: ``forward(x)`` -> final estimate; ``return_all=True`` -> stage outputs.

    ``forward_features(x)`` returns ``EnhanceOutput(image, stage_outputs, features)``, ``features``
    being f_en_last of the final stage.  ``stages`` overrides the number of recursive stages (the
    weights are shared, so any count works; Table 4's cost uses 1).  ``residual="previous"``
    (default, = True): each stage outputs its input estimate plus ``head_scale`` x a correction
    from a zero-initialised Conv11, so the untrained net is the identity; "input": the
    correction is added to the bad image (PReNet's form); "none" (= False): Table 1's strict
    reading (Conv11 emits the image).  See the module docstring for why.
    ``grad_checkpoint`` (on by default: the low-memory form) keeps only each block's input in a
    training step and recomputes the block in backward (``EnhanceStage``); outputs, gradients and
    BatchNorm statistics are unchanged.  ``grad_checkpoint=False`` trades that memory for speed;
    ``"layer"`` also recomputes each harmonic layer inside the block's recomputation (the
    least memory, the slowest).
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
        residual: bool | str = "previous",
        head_scale: float = 0.1,
        grad_checkpoint: bool | str = True,
        dw_relu: bool = False,
    ):
        super().__init__()
        self.stages = stages
        modes = {True: "previous", False: "none", **{m: m for m in ("input", "previous", "none")}}
        if residual not in modes:
            raise ValueError(f"residual must be one of input, previous, none; got {residual!r}")
        self.residual = modes[residual]
        self.stage = EnhanceStage(
            n_layers,
            growth,
            channels,
            grmul=grmul,
            layer=layer,
            block_output=block_output,
            last_width=last_width,
            transition=transition,
            dw_relu=dw_relu,
            zero_head=self.residual != "none",
            head_scale=head_scale if self.residual != "none" else 1.0,
        )
        self.grad_checkpoint = grad_checkpoint

    @property
    def grad_checkpoint(self) -> bool | str:
        """Activation checkpointing in training; settable: False, True (per block,
        ``EnhanceStage``) or ``"layer"`` (per block, and inside each block's recomputation per
        harmonic layer: ~26 % less peak memory than per block for ~18 % more time, ours71 at
        128 x 256 on one thread)."""
        if not self.stage.grad_checkpoint:
            return False
        return "layer" if self.stage.blocks[0].checkpoint_layers else True

    @grad_checkpoint.setter
    def grad_checkpoint(self, on: bool | str) -> None:
        if on not in (False, True, "block", "layer"):
            raise ValueError(f"grad_checkpoint must be false, true, block or layer; got {on!r}")
        self.stage.grad_checkpoint = bool(on)
        for block in self.stage.blocks:
            block.checkpoint_layers = on == "layer"

    def forward_features(self, bad: Tensor, stages: int | None = None) -> EnhanceOutput:
        x = bad
        outs: list[Tensor] = []
        feat = bad
        for _ in range(self.stages if stages is None else stages):
            y, feat = self.stage(torch.cat((bad, x), 1))
            x = {"input": bad, "previous": x, "none": 0}[self.residual] + y
            outs.append(x)
        return EnhanceOutput(outs[-1], outs, feat)

    def concat_sites(self) -> Iterator[tuple[nn.Module, str, list[int], nn.Module | None]]:
        """Where the network reads a channel concat (see ``HBlock.concat_sites``)."""
        return self.stage.concat_sites()

    def forward(self, x: Tensor, return_all: bool = False, stages: int | None = None):
        out = self.forward_features(x, stages=stages)
        return out.stage_outputs if return_all else out.image


# the keywords that set the network's function whose defaults changed: every new checkpoint stores
# them (``pin_kwargs``, OursNet's own defaults); one without them was trained with the old
# defaults (``stored_kwargs``)
FORM_DEFAULTS = MappingProxyType(
    {
        k: inspect.signature(OursNet).parameters[k].default
        for k in ("residual", "head_scale", "dw_relu")
    }
)
LEGACY_FORM = MappingProxyType({"residual": "none", "head_scale": 1.0, "dw_relu": True})


def pin_kwargs(kw: dict) -> dict:
    """``kw`` with the current output-form defaults written out."""
    return {**FORM_DEFAULTS, **kw}


def stored_kwargs(kw: dict) -> dict:
    """Keywords of a stored checkpoint; before the form was pinned, ``residual=True`` meant
    adding the bad image (today's "input") and the other defaults were ``LEGACY_FORM``'s."""
    if "dw_relu" in kw:
        return kw
    if kw.get("residual") is True:
        kw["residual"] = "input"
    return {**LEGACY_FORM, **kw}


INFO = ModelInfo(default_loss="charbonnier", streamable=True)


def _with_form_keywords(factory):
    factory.pin_kwargs = pin_kwargs
    factory.stored_kwargs = stored_kwargs
    return factory


@register("ours71", INFO)
@_with_form_keywords
def ours71(**kw) -> OursNet:
    """71-layer version: 5 HBlocks (8, 16, 16, 16, 4 layers; k = 14, 16, 20, 20, 40)."""
    kw.setdefault("n_layers", (8, 16, 16, 16, 4))
    kw.setdefault("growth", (14, 16, 20, 20, 40))
    return OursNet(**kw)


@register("ours33", INFO)
@_with_form_keywords
def ours33(**kw) -> OursNet:
    """33-layer version: 3 HBlocks (8, 16, 2 layers; k = 14, 16, 40)."""
    kw.setdefault("n_layers", (8, 16, 2))
    kw.setdefault("growth", (14, 16, 40))
    return OursNet(**kw)

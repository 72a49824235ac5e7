"""RESCAN (Li et al., "Recurrent Squeeze-and-Excitation Context Aggregation Net for Single Image
Deraining", ECCV 2018), configuration uint='GRU', use_se=True, depth=7, channel=24, stage_num=4,
frame='Add', re-implemented after the official ``config/model.py`` (XiaLiPKU/RESCAN).

One stage runs ``depth - 2 = 5`` recurrent units (the first 3 -> 24 with dilation 1, then
24 -> 24 with dilations 1, 2, 4, 8) and the decoder (conv 3x3 24 -> 24, SE, LeakyReLU(0.2),
conv 1x1 24 -> 3).  Each recurrent unit is RESCAN's conv-GRU: the input convs are dilated, the
hidden-state convs are not; in the first stage (no state yet) h = sigmoid(W_xz x) * tanh(W_xn x);
later
z = sigmoid(W_xz x + W_hz h), r = sigmoid(W_xr x + W_hr h), n = tanh(W_xn x + W_hn (r * h)),
h = (1 - z) h + z n; then h = LeakyReLU(SE(h)), which is both the unit's output and its next state.
The SE block squeezes to ``reduction = 6`` hidden units (the official code passes 6 as the hidden
width, not channel / 6), which with the five per-unit SE blocks gives exactly 149,823 parameters.

How the output is formed: the network predicts rain layers.  Stage i outputs
R_i = dec(...) + R_{i-1} (frame 'Add'; as in the official code the previous R is detached, so each
stage's loss trains its own increment), and the next stage's input is
O - R_i where O is the rainy input.  The image estimate of stage i is O - R_i; ``forward`` returns
O - R_last, ``return_all`` the four estimates, ``forward_features`` also the rain layers R_i.

The Table 4 cost (258.57 G, thop convention incl. LeakyReLU and SE pooling) covers all 4 stages; the
first stage is cheaper (no hidden-state convs).  State-dict keys equal the official ones.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from .registry import ModelInfo, register


class RescanOutput(NamedTuple):
    image: Tensor  # O - R_last
    stage_outputs: list[Tensor]  # O - R_i per stage
    features: Tensor  # decoder features before its last 1x1 conv (last stage), N x 24 x H x W
    rain_layers: list[Tensor]  # accumulated rain estimates R_i (what the official net returns)


class SEBlock(nn.Module):
    """Squeeze-and-excitation as in RESCAN: Linear(c, hidden)-ReLU-Linear(hidden, c)-sigmoid."""

    def __init__(self, channels: int, hidden: int = 6):
        super().__init__()
        self.avg_pool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Sequential(
            nn.Linear(channels, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, channels),
            nn.Sigmoid(),
        )

    def forward(self, x: Tensor) -> Tensor:
        n, c = x.shape[:2]
        w = self.fc(self.avg_pool(x).view(n, c)).view(n, c, 1, 1)
        return x * w


class ConvGRU(nn.Module):
    """RESCAN's convolutional GRU unit (dilated input convs, plain hidden convs, SE + LeakyReLU)."""

    def __init__(
        self, cin: int, cout: int, kernel: int = 3, dilation: int = 1, use_se: bool = True
    ):
        super().__init__()
        px = dilation * (kernel - 1) // 2
        ph = (kernel - 1) // 2
        self.conv_xz = nn.Conv2d(cin, cout, kernel, padding=px, dilation=dilation)
        self.conv_xr = nn.Conv2d(cin, cout, kernel, padding=px, dilation=dilation)
        self.conv_xn = nn.Conv2d(cin, cout, kernel, padding=px, dilation=dilation)
        self.conv_hz = nn.Conv2d(cout, cout, kernel, padding=ph)
        self.conv_hr = nn.Conv2d(cout, cout, kernel, padding=ph)
        self.conv_hn = nn.Conv2d(cout, cout, kernel, padding=ph)
        self.se = SEBlock(cout, 6) if use_se else nn.Identity()
        self.relu = nn.LeakyReLU(0.2)

    def forward(self, x: Tensor, h: Tensor | None = None) -> Tensor:
        if h is None:
            h = torch.sigmoid(self.conv_xz(x)) * torch.tanh(self.conv_xn(x))
        else:
            z = torch.sigmoid(self.conv_xz(x) + self.conv_hz(h))
            r = torch.sigmoid(self.conv_xr(x) + self.conv_hr(h))
            n = torch.tanh(self.conv_xn(x) + self.conv_hn(r * h))
            h = (1 - z) * h + z * n
        return self.relu(self.se(h))


@register("rescan", ModelInfo(default_loss="rescan_mse"))
class RESCAN(nn.Module):
    """RESCAN (GRU, SE, depth 7, 24 channels, 4 stages); ``forward(x)`` -> the derained image."""

    def __init__(
        self,
        channels: int = 24,
        depth: int = 7,
        stages: int = 4,
        use_se: bool = True,
        detach_accumulation: bool = True,
    ):
        super().__init__()
        if depth < 3:
            raise ValueError("depth must be >= 3")
        self.stages = stages
        self.detach_accumulation = detach_accumulation
        self.rnns = nn.ModuleList(
            [ConvGRU(3, channels, 3, 1, use_se)]
            + [ConvGRU(channels, channels, 3, 2**i, use_se) for i in range(depth - 3)]
        )
        self.dec = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1),
            SEBlock(channels, 6) if use_se else nn.Identity(),
            nn.LeakyReLU(0.2),
            nn.Conv2d(channels, 3, 1),
        )

    def forward_features(self, x: Tensor, stages: int | None = None) -> RescanOutput:
        ori = x
        states: list[Tensor | None] = [None] * len(self.rnns)
        rains: list[Tensor] = []
        feat = x
        for i in range(self.stages if stages is None else stages):
            for j, rnn in enumerate(self.rnns):
                x = rnn(x, states[j])
                states[j] = x
            feat = self.dec[2](self.dec[1](self.dec[0](x)))
            r = self.dec[3](feat)
            if i > 0:
                prev = rains[-1].detach() if self.detach_accumulation else rains[-1]
                r = r + prev
            rains.append(r)
            x = ori - r
        images = [ori - r for r in rains]
        return RescanOutput(images[-1], images, feat, rains)

    def forward(self, x: Tensor, return_all: bool = False, stages: int | None = None):
        out = self.forward_features(x, stages=stages)
        return out.stage_outputs if return_all else out.image

"""PReNet (Ren et al., "Progressive Image Deraining Networks: A Better and Simpler Baseline",
CVPR 2019).

Re-implemented after the official ``networks.PReNet`` (csdwren/PReNet): 6 recursive iterations,
each ``x = concat(input, x_prev)`` (6 ch) -> conv 3x3 -> 32 + ReLU -> conv-LSTM (4 gate convs 3x3
on concat(x, h), 64 -> 32; sigmoid i, f, o; tanh g; c = f*c + i*g, h = o*tanh(c)) -> 5 residual
blocks (conv-ReLU-conv-ReLU, + skip, ReLU) -> conv 3x3 -> 3 -> + input.  x^0 is the input, h and c
start at 0.  Parameters: 168,963.  The state-dict keys equal the official ones (``conv0.0.weight``,
``res_conv1.2.bias``, ``conv_i.0.weight``, ``conv.0.weight``, ...), so official checkpoints load.

The cost in Table 4 (531.51 G, thop convention) covers all 6 iterations.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .common import EnhanceOutput
from .registry import ModelInfo, register


def _conv_relu(cin: int, cout: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, 1, 1), nn.ReLU()]


@register("prenet", ModelInfo(default_loss="neg_ssim", streamable=True))
class PReNet(nn.Module):
    """Progressive recurrent network; ``forward(x)`` returns the last iteration's estimate."""

    def __init__(self, iterations: int = 6, channels: int = 32, num_res_blocks: int = 5):
        super().__init__()
        self.iterations = iterations
        self.channels = channels
        self.num_res_blocks = num_res_blocks
        c = channels
        self.conv0 = nn.Sequential(*_conv_relu(6, c))
        for i in range(1, num_res_blocks + 1):
            self.add_module(f"res_conv{i}", nn.Sequential(*_conv_relu(c, c), *_conv_relu(c, c)))
        self.conv_i = nn.Sequential(nn.Conv2d(2 * c, c, 3, 1, 1), nn.Sigmoid())
        self.conv_f = nn.Sequential(nn.Conv2d(2 * c, c, 3, 1, 1), nn.Sigmoid())
        self.conv_g = nn.Sequential(nn.Conv2d(2 * c, c, 3, 1, 1), nn.Tanh())
        self.conv_o = nn.Sequential(nn.Conv2d(2 * c, c, 3, 1, 1), nn.Sigmoid())
        self.conv = nn.Sequential(nn.Conv2d(c, 3, 3, 1, 1))

    def forward_features(self, inp: Tensor, iterations: int | None = None) -> EnhanceOutput:
        steps = self.iterations if iterations is None else iterations
        h = c = None  # the LSTM state starts at 0 (zeros_like keeps the graph free of shapes)
        x = inp
        outs: list[Tensor] = []
        feat = inp
        for _ in range(steps):
            x = self.conv0(torch.cat((inp, x), 1))
            if h is None or c is None:
                h, c = torch.zeros_like(x), torch.zeros_like(x)
            xh = torch.cat((x, h), 1)
            gi, gf, gg, go = self.conv_i(xh), self.conv_f(xh), self.conv_g(xh), self.conv_o(xh)
            c = gf * c + gi * gg
            h = go * torch.tanh(c)
            x = h
            for j in range(1, self.num_res_blocks + 1):
                x = F.relu(getattr(self, f"res_conv{j}")(x) + x)
            feat = x
            x = self.conv(x) + inp
            outs.append(x)
        return EnhanceOutput(outs[-1], outs, feat)

    def forward(self, x: Tensor, return_all: bool = False, iterations: int | None = None):
        out = self.forward_features(x, iterations=iterations)
        return out.stage_outputs if return_all else out.image

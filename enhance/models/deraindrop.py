"""DeRaindrop (Qian et al., "Attentive Generative Adversarial Network for Raindrop Removal from a
Single Image", CVPR 2018): the generator of the official PyTorch release (rui1996/DeRaindrop,
``models/generator.py``) and its discriminator.

Generator, 6,244,362 parameters:

* attentive-recurrent network, 4 steps: ``concat(input, mask)`` (4 ch, mask starts at 0.5) ->
  conv 3x3 -> 32 + ReLU -> 5 residual blocks (conv-ReLU-conv-ReLU, + skip, ReLU) -> conv-LSTM
  (gates on concat(x, h), 64 -> 32, h and c start at 0) -> conv 3x3 32 -> 1 = attention map A_t
  (no activation);
* contextual autoencoder on ``concat(input, A_4)``: conv 5x5 -> 64, two stride-2 stages (128 @ 1/2,
  256 @ 1/4), two convs, four dilated convs (2, 4, 8, 16), two convs, then two upsampling stages
  (transposed conv 4x4 /2 + reflection pad (1,0,1,0) + 2x2 average pool, ReLU) with skip additions,
  conv 64 -> 32, conv 32 -> 3 = the image.  Side outputs ``frame1`` (1/4 scale, from the 256-ch
  features) and ``frame2`` (1/2 scale, from the 128-ch features) feed the multi-scale loss.

H and W must be multiples of 4.  State-dict keys equal the official ones.  The Table 4 cost
(716.39 G) is one forward of this generator in the thop 0.0.31 convention.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .registry import ModelInfo, register

# two stride-2 stages down and up: the input's H and W must be multiples of 4
INFO = ModelInfo(input_multiple=4, default_loss="deraindrop")


class DeRaindropOutput(NamedTuple):
    image: Tensor  # final estimate, N x 3 x H x W
    stage_outputs: list[Tensor]  # multi-scale outputs [frame1 (1/4), frame2 (1/2), image]
    features: Tensor  # conv10 output (32 ch, full size): last feature map before the output conv
    attention_maps: list[Tensor]  # the 4 attention maps A_1..A_4, N x 1 x H x W
    frame1: Tensor  # N x 3 x H/4 x W/4
    frame2: Tensor  # N x 3 x H/2 x W/2


def _cr(cin: int, cout: int, k: int = 3, s: int = 1, p: int = 1, d: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, p, dilation=d), nn.ReLU())


def _res(c: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c, c, 3, 1, 1), nn.ReLU(), nn.Conv2d(c, c, 3, 1, 1), nn.ReLU())


def _up(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose2d(cin, cout, 4, 2, 1),
        nn.ReflectionPad2d((1, 0, 1, 0)),
        nn.AvgPool2d(2, stride=1),
        nn.ReLU(),
    )


@register("deraindrop", INFO)
class DeRaindropGenerator(nn.Module):
    """Attentive-recurrent network + contextual autoencoder; ``forward(x)`` returns the image."""

    def __init__(self, iterations: int = 4):
        super().__init__()
        self.iterations = iterations
        self.det_conv0 = _cr(4, 32)
        for i in range(1, 6):
            self.add_module(f"det_conv{i}", _res(32))
        self.conv_i = nn.Sequential(nn.Conv2d(64, 32, 3, 1, 1), nn.Sigmoid())
        self.conv_f = nn.Sequential(nn.Conv2d(64, 32, 3, 1, 1), nn.Sigmoid())
        self.conv_g = nn.Sequential(nn.Conv2d(64, 32, 3, 1, 1), nn.Tanh())
        self.conv_o = nn.Sequential(nn.Conv2d(64, 32, 3, 1, 1), nn.Sigmoid())
        self.det_conv_mask = nn.Sequential(nn.Conv2d(32, 1, 3, 1, 1))
        self.conv1 = _cr(4, 64, 5, 1, 2)
        self.conv2 = _cr(64, 128, 3, 2, 1)
        self.conv3 = _cr(128, 128)
        self.conv4 = _cr(128, 256, 3, 2, 1)
        self.conv5 = _cr(256, 256)
        self.conv6 = _cr(256, 256)
        self.diconv1 = _cr(256, 256, 3, 1, 2, 2)
        self.diconv2 = _cr(256, 256, 3, 1, 4, 4)
        self.diconv3 = _cr(256, 256, 3, 1, 8, 8)
        self.diconv4 = _cr(256, 256, 3, 1, 16, 16)
        self.conv7 = _cr(256, 256)
        self.conv8 = _cr(256, 256)
        self.deconv1 = _up(256, 128)
        self.conv9 = _cr(128, 128)
        self.deconv2 = _up(128, 64)
        self.conv10 = _cr(64, 32)
        self.outframe1 = _cr(256, 3)
        self.outframe2 = _cr(128, 3)
        self.output = nn.Sequential(nn.Conv2d(32, 3, 3, 1, 1))

    def attention(self, inp: Tensor) -> list[Tensor]:
        """The attentive-recurrent network: the list of attention maps A_1..A_T."""
        n, _, hgt, wid = inp.shape
        mask = inp.new_full((n, 1, hgt, wid), 0.5)
        h = inp.new_zeros(n, 32, hgt, wid)
        c = inp.new_zeros(n, 32, hgt, wid)
        masks: list[Tensor] = []
        for _ in range(self.iterations):
            x = self.det_conv0(torch.cat((inp, mask), 1))
            for j in range(1, 6):
                x = F.relu(getattr(self, f"det_conv{j}")(x) + x)
            xh = torch.cat((x, h), 1)
            gi, gf, gg, go = self.conv_i(xh), self.conv_f(xh), self.conv_g(xh), self.conv_o(xh)
            c = gf * c + gi * gg
            h = go * torch.tanh(c)
            mask = self.det_conv_mask(h)
            masks.append(mask)
        return masks

    def forward_features(self, inp: Tensor) -> DeRaindropOutput:
        m = INFO.input_multiple
        if inp.shape[-2] % m or inp.shape[-1] % m:
            raise ValueError(
                f"DeRaindrop needs H and W multiples of {m}, got {tuple(inp.shape[-2:])}"
            )
        masks = self.attention(inp)
        x = self.conv1(torch.cat((inp, masks[-1]), 1))
        res1 = x
        x = self.conv3(self.conv2(x))
        res2 = x
        for name in ("conv4", "conv5", "conv6", "diconv1", "diconv2", "diconv3", "diconv4"):
            x = getattr(self, name)(x)
        x = self.conv8(self.conv7(x))
        frame1 = self.outframe1(x)
        x = self.conv9(self.deconv1(x) + res2)
        frame2 = self.outframe2(x)
        feat = self.conv10(self.deconv2(x) + res1)
        image = self.output(feat)
        return DeRaindropOutput(image, [frame1, frame2, image], feat, masks, frame1, frame2)

    def forward(self, x: Tensor, return_all: bool = False):
        out = self.forward_features(x)
        return out.stage_outputs if return_all else out.image


class DeRaindropDiscriminator(nn.Module):
    """The attentive discriminator of the official release (not registered, not in Table 4).

    conv 5x5 stack 3 -> 8 -> 16 -> 64 -> 128 -> 128 -> 128, a 1-channel attention-like map from the
    128-ch features (``conv_mask``), then conv 5x5 stride 4 -> 64 and -> 32 on features * map, and
    Linear(32*14*14, 1024) - Linear(1024, 1) - sigmoid.  Returns ``(map, probability)``.
    Two deviations from the released file: it applies ``conv7`` twice (a channel mismatch that
    cannot run), here conv7 then conv8 as the layer list intends; and an adaptive average pool to
    14 x 14 before the linear layers lets any input size through (an identity for the 224 x 224
    crops the original fully connected layer was sized for).
    """

    def __init__(self):
        super().__init__()
        self.conv1 = _cr(3, 8, 5, 1, 2)
        self.conv2 = _cr(8, 16, 5, 1, 2)
        self.conv3 = _cr(16, 64, 5, 1, 2)
        self.conv4 = _cr(64, 128, 5, 1, 2)
        self.conv5 = _cr(128, 128, 5, 1, 2)
        self.conv6 = _cr(128, 128, 5, 1, 2)
        self.conv_mask = nn.Sequential(nn.Conv2d(128, 1, 5, 1, 2))
        self.conv7 = _cr(128, 64, 5, 4, 1)
        self.conv8 = _cr(64, 32, 5, 4, 1)
        self.pool = nn.AdaptiveAvgPool2d((14, 14))
        self.fc = nn.Sequential(nn.Linear(32 * 14 * 14, 1024), nn.Linear(1024, 1), nn.Sigmoid())

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        for i in range(1, 7):
            x = getattr(self, f"conv{i}")(x)
        mask = self.conv_mask(x)
        x = self.conv8(self.conv7(x * mask))
        x = self.pool(x).flatten(1)
        return mask, self.fc(x)

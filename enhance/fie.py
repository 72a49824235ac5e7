"""Feature identity extraction (FIE) and the feature identity loss L_FI (paper section III-B/C).

``FIE(c_in)``: a 3-layer CNN (3x3 conv stride 2 + ReLU, 3x3 conv stride 2 + ReLU, 3x3 conv
stride 2; ``mid`` = 32 and ``out`` = 8 channels by default), flattened, multiplied by a FIXED
random projection to 128-d, L2-normalised onto the unit hypersphere.  The projection is a Gaussian
matrix (entries N(0, 1/128)) drawn from a CPU generator seeded with (seed, flattened size), created
lazily the first time a flattened size D is seen and registered as the non-trainable buffer
``proj_<D>`` (persistent: it is saved in ``state_dict`` and restored by ``load_state_dict``, which
creates the buffers a checkpoint holds; being seeded, it is also the same matrix in a fresh process
without any checkpoint).  It is never in ``parameters()``, so no optimiser touches it.

``FeatureIdentityLoss(c_en, c_ht)``: L_FI = || n(FIE_en(f_en)) - n(FIE_ht(f_ht)) ||^2, the squared
distance of the unit vectors (in [0, 4]), averaged over the batch.  Two FIE branches with their own
weights (and projection seeds): f_en (the enhancer's last feature map, e.g. 32 ch at full size) and
f_ht (the task network's last conv features: 16 ch full size for depth, 8 ch at 1/32 for lane, 256
ch at 1/8 for detection) differ in channels and size, so one shared first conv cannot read both;
the random projection makes the two flattened sizes comparable, as the paper intends.
Both branches' weights train with the enhancer.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

FIE_DIM = 128


class FIE(nn.Module):
    """3-layer CNN -> flatten -> fixed seeded random projection to ``dim`` -> L2 normalise."""

    def __init__(
        self,
        in_channels: int,
        mid_channels: int = 32,
        out_channels: int = 8,
        dim: int = FIE_DIM,
        seed: int = 0,
        stride: int = 2,
    ):
        super().__init__()
        self.dim, self.seed = int(dim), int(seed)
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, mid_channels, 3, stride, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid_channels, mid_channels, 3, stride, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid_channels, out_channels, 3, stride, 1),
        )

    @staticmethod
    def _name(d: int) -> str:
        return f"proj_{d}"

    def make_projection(self, d: int) -> Tensor:
        """The seeded d x dim Gaussian matrix (N(0, 1/dim) entries), on the CPU."""
        g = torch.Generator(device="cpu")
        g.manual_seed(self.seed * 1_000_003 + d)
        return torch.randn(d, self.dim, generator=g) / self.dim**0.5

    def projection(self, d: int, device) -> Tensor:
        name = self._name(d)
        if not hasattr(self, name):
            self.register_buffer(name, self.make_projection(d).to(device), persistent=True)
        p = getattr(self, name)
        if p.device != torch.device(device):
            p = p.to(device)
            setattr(self, name, p)
        return p

    def projections(self) -> dict[int, Tensor]:
        return {int(n[5:]): b for n, b in self.named_buffers() if n.startswith("proj_")}

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing, unexpected, errors
    ):
        for key, value in state_dict.items():
            if key.startswith(prefix + "proj_") and "." not in key[len(prefix) :]:
                name = key[len(prefix) :]
                if not hasattr(self, name):
                    self.register_buffer(
                        name, torch.empty_like(value, device="cpu"), persistent=True
                    )
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing, unexpected, errors
        )

    def forward(self, x: Tensor) -> Tensor:
        z = self.convs(x).flatten(1).float()
        p = self.projection(z.shape[1], z.device)
        return F.normalize(z @ p, dim=1)


class FeatureIdentityLoss(nn.Module):
    """L_FI between the enhancer's and the task network's last feature maps (two branches)."""

    def __init__(self, en_channels: int, ht_channels: int, dim: int = FIE_DIM, seed: int = 0, **kw):
        super().__init__()
        self.fie_en = FIE(en_channels, dim=dim, seed=seed, **kw)
        self.fie_ht = FIE(ht_channels, dim=dim, seed=seed + 1, **kw)

    def embed(self, f_en: Tensor, f_ht: Tensor) -> tuple[Tensor, Tensor]:
        return self.fie_en(f_en), self.fie_ht(f_ht)

    def forward(self, f_en: Tensor, f_ht: Tensor) -> Tensor:
        a, b = self.embed(f_en, f_ht)
        return ((a - b) ** 2).sum(1).mean()

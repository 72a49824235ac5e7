"""Training losses: the paper's Charbonnier recovery loss and each baseline's own published loss.

Every loss takes ``(out, degraded, clean)`` with ``out`` the model's ``forward_features(degraded)``
(a NamedTuple with at least ``image`` and ``stage_outputs``) and returns ``(loss, parts)``: a
scalar float32 tensor and a dict of float logging terms.  Losses are computed in float32 even
under bf16 / fp16 autocast.

* ``charbonnier`` (ours71, ours33; the paper's L_R, eq. 1): the paper prints
  L_R = || sqrt((I_pred - I_GT)^2) ||_2^2 + eps^2 with eps = 5e-3, citing LapSRN (Lai et al. 2017),
  whose Charbonnier penalty is rho(x) = sqrt(x^2 + eps^2) summed over pixels; we read the printed
  formula as that penalty and take its mean over pixels and channels (images in [0, 1]):
  L_R = mean(sqrt((I_pred - I_GT)^2 + eps^2)).  Applied to the final stage's output;
  ``charbonnier_stages`` averages it over the 3 recursive stage outputs instead (one reading of
  the paper's "stage-wise manner").  The task losses L_HT and L_FI need the frozen task networks
  and are not part of this harness (Table 2 is about enhancement alone).
* ``neg_ssim`` (PReNet): the PReNet paper trains with the negative SSIM of the final output, and
  its official code does the same (``loss = -ssim(out, target)``); SSIM here is pytorch_msssim's
  (Gaussian window 11, sigma 1.5, valid borders; the official code zero-pads the window instead).
* ``rescan_mse`` (RESCAN): the official code sums an MSE per stage on the predicted rain layers
  R_i against R = O - B; since O - R_i is the stage's image, that equals the summed MSE of the
  stage images against the clean image, which is what is computed here.
* ``deraindrop`` (DeRaindrop generator; Qian et al. 2018, eqs. 5-8):
  L_ATT = sum_t 0.8^(4 - t) MSE(A_t, M) over the 4 attention maps, with M the binary mask where
  the degraded image differs from the clean one by more than 30 (of 255, largest channel) -- the
  paper's raindrop mask; our degraded images also carry streaks and haze, so M marks them too.
  L_M = 0.6 MSE(S_1/4, T_1/4) + 0.8 MSE(S_1/2, T_1/2) + 1.0 MSE(O, T), targets area-downsampled.
  Left out: the perceptual loss L_P (MSE of ImageNet-pretrained VGG16 features: the pretrained
  weights cannot be fetched offline) and the adversarial term 0.01 L_GAN with the attentive
  discriminator (``enhance.models.DeRaindropDiscriminator`` exists but is not trained here; the
  official release ships no training code).  So this trains the generator with L_ATT + L_M.
* ``mse``: plain MSE of the final image (any model; for comparisons).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch.nn import functional as F

from enhance.models.registry import is_model, model_info

CHARBONNIER_EPS = 5e-3
DERAINDROP_THETA = 0.8
DERAINDROP_MASK_THRESHOLD = 30.0 / 255.0
DERAINDROP_SCALE_WEIGHTS = (0.6, 0.8, 1.0)


def charbonnier(pred: Tensor, target: Tensor, eps: float = CHARBONNIER_EPS) -> Tensor:
    """mean(sqrt((pred - target)^2 + eps^2)), in float32."""
    d = pred.float() - target.float()
    return torch.sqrt(d * d + eps * eps).mean()


def ssim_loss(pred: Tensor, target: Tensor) -> Tensor:
    """-SSIM (Gaussian 11, sigma 1.5) of images in [0, 1]."""
    from pytorch_msssim import ssim

    return -ssim(pred.float(), target.float(), data_range=1.0, size_average=True)


def raindrop_mask(degraded: Tensor, clean: Tensor, threshold: float = DERAINDROP_MASK_THRESHOLD):
    """DeRaindrop's binary attention target: |degraded - clean| > 30/255 (max over channels)."""
    diff = (degraded.float() - clean.float()).abs().amax(1, keepdim=True)
    return (diff > threshold).float()


LossFn = Callable[[object, Tensor, Tensor], tuple[Tensor, dict]]


def loss_charbonnier(out, degraded: Tensor, clean: Tensor) -> tuple[Tensor, dict]:
    loss = charbonnier(out.image, clean)
    return loss, {"charbonnier": float(loss.detach())}


def loss_charbonnier_stages(out, degraded: Tensor, clean: Tensor) -> tuple[Tensor, dict]:
    terms = [charbonnier(x, clean) for x in out.stage_outputs]
    loss = torch.stack(terms).mean()
    return loss, {"charbonnier_final": float(terms[-1].detach())}


def loss_neg_ssim(out, degraded: Tensor, clean: Tensor) -> tuple[Tensor, dict]:
    loss = ssim_loss(out.image, clean)
    return loss, {"ssim": float(-loss.detach())}


def loss_rescan_mse(out, degraded: Tensor, clean: Tensor) -> tuple[Tensor, dict]:
    terms = [F.mse_loss(x.float(), clean.float()) for x in out.stage_outputs]
    loss = torch.stack(terms).sum()
    return loss, {"mse_final": float(terms[-1].detach())}


def loss_deraindrop(out, degraded: Tensor, clean: Tensor) -> tuple[Tensor, dict]:
    mask = raindrop_mask(degraded, clean)
    maps = out.attention_maps
    n = len(maps)
    l_att = sum(
        DERAINDROP_THETA ** (n - 1 - t) * F.mse_loss(a.float(), mask) for t, a in enumerate(maps)
    )
    c = clean.float()
    t4 = F.interpolate(c, size=out.frame1.shape[-2:], mode="area")
    t2 = F.interpolate(c, size=out.frame2.shape[-2:], mode="area")
    w4, w2, w1 = DERAINDROP_SCALE_WEIGHTS
    l_m = (
        w4 * F.mse_loss(out.frame1.float(), t4)
        + w2 * F.mse_loss(out.frame2.float(), t2)
        + w1 * F.mse_loss(out.image.float(), c)
    )
    loss = l_att + l_m
    return loss, {"att": float(l_att.detach()), "multiscale": float(l_m.detach())}


def loss_mse(out, degraded: Tensor, clean: Tensor) -> tuple[Tensor, dict]:
    loss = F.mse_loss(out.image.float(), clean.float())
    return loss, {"mse": float(loss.detach())}


LOSSES: dict[str, LossFn] = {
    "charbonnier": loss_charbonnier,
    "charbonnier_stages": loss_charbonnier_stages,
    "neg_ssim": loss_neg_ssim,
    "rescan_mse": loss_rescan_mse,
    "deraindrop": loss_deraindrop,
    "mse": loss_mse,
}


def resolve_loss(name: str, model: str) -> str:
    """The loss name for ``--loss name`` ('auto' = the model's own, its registered
    ``ModelInfo.default_loss``; Charbonnier for a name not registered)."""
    if name == "auto":
        return model_info(model).default_loss if is_model(model) else "charbonnier"
    if name not in LOSSES:
        raise ValueError(f"unknown loss {name!r}; choose from auto, {', '.join(LOSSES)}")
    return name


def get_loss(name: str) -> LossFn:
    return LOSSES[name]

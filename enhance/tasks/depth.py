"""Monocular depth (KITTI): a Monodepth2-style ResNet-18 encoder + decoder, trained supervised.

Network (Godard et al., Monodepth2, ``networks/resnet_encoder.py`` and ``depth_decoder.py``):
the encoder is a torchvision ResNet (``encoder.encoder.*`` keys; input normalised as
(x - 0.45) / 0.225); the decoder has Monodepth2's layout (``decoder.decoder.{i}``: its ConvBlocks
and Conv3x3s in the order of its ``convs`` OrderedDict, upconv (4,0), (4,1), ..., (0,1), then
dispconv 0-3; reflection padding, ELU, nearest 2x upsampling, skips) with sigmoid disparities
at 4 scales.  Depth = 1 / (1/max + (1/min - 1/max) disp), min 0.1 m, max 100 m
(``disp_to_depth``).  So Monodepth2's ``encoder.pth`` (minus fc / height / width / use_stereo)
and ``depth.pth`` load with the same keys under ``encoder.`` / ``decoder.``
(``monodepth2_state_dict``; ``load_task`` accepts {"encoder": ..., "depth": ...}).
f_ht_last is the input of the finest disparity conv (16 ch at full resolution).

No pretrained weights are available here, so the network trains from scratch with supervision
(the ground truth exists in the shards): the loss is Eigen's scale-invariant log error
sqrt(mean(g^2) - lambda mean(g)^2), g = log d_pred - log d_gt, lambda = 0.85 (BTS' variance focus),
at the valid pixels of each image, averaged over the 4 scales upsampled bilinearly to full size
(Monodepth2's multi-scale style).  ``loss="l1_inv"`` is L1 on inverse depth instead.

Ground truth: a shard's sparse LiDAR ``depth_gt`` (KITTI) when present, else its dense ``depth``
(the demo scenes have exact analytic depth; +inf sky becomes "no ground truth").

Metrics (Monodepth2 ``evaluate_depth.py``): per image, pixels with MIN_DEPTH (1e-3) < gt < MAX_DEPTH
(80 m) inside the Garg crop (rows 0.40810811-0.99189189 H, cols 0.03594771-0.96405229 W of KITTI's
1242 x 375 geometry, applied as the same fractions at any size); optional median scaling
(off by default: the network is trained on metric depth); predictions clamped to [1e-3, 80];
abs rel, sq rel, RMSE, RMSE log, delta < 1.25^k; the mean over images.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .base import ResNetBody, Task, drop_fc, register_task

MIN_DEPTH, MAX_DEPTH = 1e-3, 80.0  # evaluation (Monodepth2)
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)  # rows, rows, cols, cols (fractions)
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


class Conv3x3(nn.Module):
    """Monodepth2's padded 3x3 conv (``pad`` + ``conv``)."""

    def __init__(self, cin: int, cout: int, use_refl: bool = True):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1) if use_refl else nn.ZeroPad2d(1)
        self.conv = nn.Conv2d(int(cin), int(cout), 3)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = Conv3x3(cin, cout)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.nonlin(self.conv(x))


class ResnetEncoder(nn.Module):
    """Monodepth2's ResnetEncoder: ``self.encoder`` is the ResNet; returns 5 feature maps."""

    def __init__(self, num_layers: int = 18):
        super().__init__()
        self.encoder = ResNetBody(num_layers)
        self.num_ch_enc = np.array(self.encoder.channels)

    def forward(self, x: Tensor) -> list[Tensor]:
        return self.encoder((x - 0.45) / 0.225)


class DepthDecoder(nn.Module):
    """Monodepth2's DepthDecoder (``scales=range(4)``, one output channel, skips)."""

    def __init__(self, num_ch_enc, scales=range(4), num_output_channels: int = 1):
        super().__init__()
        self.scales = list(scales)
        self.num_ch_enc = [int(c) for c in num_ch_enc]
        self.num_ch_dec = [16, 32, 64, 128, 256]
        convs: OrderedDict = OrderedDict()
        for i in range(4, -1, -1):
            cin = self.num_ch_enc[-1] if i == 4 else self.num_ch_dec[i + 1]
            convs[("upconv", i, 0)] = ConvBlock(cin, self.num_ch_dec[i])
            cin = self.num_ch_dec[i] + (self.num_ch_enc[i - 1] if i > 0 else 0)
            convs[("upconv", i, 1)] = ConvBlock(cin, self.num_ch_dec[i])
        for s in self.scales:
            convs[("dispconv", s)] = Conv3x3(self.num_ch_dec[s], num_output_channels)
        self._keys = list(convs)
        self.decoder = nn.ModuleList(list(convs.values()))
        self.sigmoid = nn.Sigmoid()

    def _conv(self, key) -> nn.Module:
        return self.decoder[self._keys.index(key)]

    def forward(self, feats: list[Tensor]) -> tuple[list[Tensor], Tensor]:
        """([disp at scale 0, 1, 2, 3], features before the scale-0 dispconv)."""
        disps: dict[int, Tensor] = {}
        x = feats[-1]
        last = x
        for i in range(4, -1, -1):
            x = self._conv(("upconv", i, 0))(x)
            x = [F.interpolate(x, scale_factor=2, mode="nearest")]
            if i > 0:
                x += [feats[i - 1]]
            x = self._conv(("upconv", i, 1))(torch.cat(x, 1))
            if i in self.scales:
                if i == 0:
                    last = x
                disps[i] = self.sigmoid(self._conv(("dispconv", i))(x))
        return [disps[s] for s in sorted(disps)], last


def disp_to_depth(disp: Tensor, min_depth: float = 0.1, max_depth: float = 100.0) -> Tensor:
    """Monodepth2: sigmoid disparity -> depth in [min_depth, max_depth]."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


class DepthNet(nn.Module):
    """Encoder + decoder; ``forward`` -> {"disp": [4 scales], "depth": full-res depth (m),
    "features": f_ht_last}.  Inputs whose sides are not multiples of 32 (or are under 64) are
    padded (replicate) and the outputs cropped back."""

    def __init__(self, num_layers: int = 18, min_depth: float = 0.1, max_depth: float = 100.0):
        super().__init__()
        self.encoder = ResnetEncoder(num_layers)
        self.decoder = DepthDecoder(self.encoder.num_ch_enc)
        self.min_depth, self.max_depth = min_depth, max_depth
        self.feature_channels = self.decoder.num_ch_dec[0]

    def forward(self, x: Tensor) -> dict:
        h, w = x.shape[-2:]
        # sides to multiples of 32, at least 64 (the 1/32 map must be >= 2 px for the
        # reflection padding of the first decoder conv)
        ph, pw = max(64, h + (-h) % 32) - h, max(64, w + (-w) % 32) - w
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        disps, feat = self.decoder(self.encoder(x))
        if ph or pw:
            disps = [d[..., : -(-h // 2**s), : -(-w // 2**s)] for s, d in enumerate(disps)]
            feat = feat[..., :h, :w]
        depth = disp_to_depth(disps[0], self.min_depth, self.max_depth)
        return {"disp": disps, "depth": depth, "features": feat}


# --------------------------------------------------------------------------------------------
# losses and metrics
# --------------------------------------------------------------------------------------------


def valid_mask(gt: Tensor, max_depth: float) -> Tensor:
    return torch.isfinite(gt) & (gt > MIN_DEPTH) & (gt < max_depth)


def silog_loss(pred: Tensor, gt: Tensor, mask: Tensor, lam: float = 0.85) -> Tensor:
    """Mean over images of sqrt(mean(g^2) - lam mean(g)^2), g = log pred - log gt at ``mask``."""
    losses = []
    for p, g, m in zip(pred, gt, mask, strict=True):
        if not bool(m.any()):
            continue
        d = torch.log(p[m]) - torch.log(g[m])
        losses.append(torch.sqrt((d * d).mean() - lam * d.mean() ** 2 + 1e-8))
    return torch.stack(losses).mean() if losses else pred.sum() * 0.0


def l1_inv_loss(pred: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    if not bool(mask.any()):
        return pred.sum() * 0.0
    return (1.0 / pred[mask] - 1.0 / gt[mask]).abs().mean()


def compute_errors(gt: np.ndarray, pred: np.ndarray) -> dict:
    """Monodepth2's ``compute_errors`` on 1-D arrays of valid pixels."""
    thresh = np.maximum(gt / pred, pred / gt)
    a1 = (thresh < 1.25).mean()
    a2 = (thresh < 1.25**2).mean()
    a3 = (thresh < 1.25**3).mean()
    rmse = np.sqrt(((gt - pred) ** 2).mean())
    rmse_log = np.sqrt(((np.log(gt) - np.log(pred)) ** 2).mean())
    abs_rel = np.mean(np.abs(gt - pred) / gt)
    sq_rel = np.mean(((gt - pred) ** 2) / gt)
    return dict(abs_rel=abs_rel, sq_rel=sq_rel, rmse=rmse, rmse_log=rmse_log, a1=a1, a2=a2, a3=a3)


def eval_mask(gt: np.ndarray, crop: str | None = "garg", max_depth: float = MAX_DEPTH):
    """Valid pixels of one ground-truth map (Monodepth2: MIN < gt < MAX, inside the crop)."""
    h, w = gt.shape
    mask = np.isfinite(gt) & (gt > MIN_DEPTH) & (gt < max_depth)
    if crop == "garg":
        r0, r1, c0, c1 = (np.array(GARG_CROP) * [h, h, w, w]).astype(np.int32)
        crop_mask = np.zeros_like(mask)
        crop_mask[r0:r1, c0:c1] = True
        mask &= crop_mask
    elif crop is not None:
        raise ValueError(f"unknown crop {crop!r}; choose garg or None")
    return mask


def image_errors(
    pred: np.ndarray,
    gt: np.ndarray,
    crop: str | None = "garg",
    median_scaling: bool = False,
    max_depth: float = MAX_DEPTH,
) -> dict | None:
    """Monodepth2's errors of one image (None without valid ground truth); with median scaling
    also its ``ratio`` median(gt) / median(pred)."""
    gt = np.asarray(gt, np.float64)
    pred = np.asarray(pred, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ")
    mask = eval_mask(gt, crop, max_depth)
    if not mask.any():
        return None
    p, g = pred[mask], gt[mask]
    ratio = None
    if median_scaling:
        ratio = np.median(g) / np.median(p)
        p = p * ratio
    p = np.clip(p, MIN_DEPTH, max_depth)
    row = compute_errors(g, p)
    if ratio is not None:
        row["ratio"] = ratio
    return row


def reduce_errors(rows: list[dict | None]) -> dict:
    """The mean over images with ground truth (``n_images`` of them) of per-image errors."""
    rows = [r for r in rows if r is not None]
    out = {k: float(np.mean([r[k] for r in rows])) if rows else float("nan") for k in METRICS}
    out["n_images"] = len(rows)
    ratios = [r["ratio"] for r in rows if "ratio" in r]
    if ratios:
        out["median_ratio"] = float(np.median(ratios))
    return out


def depth_metrics(
    preds: list[np.ndarray],
    gts: list[np.ndarray],
    crop: str | None = "garg",
    median_scaling: bool = False,
    max_depth: float = MAX_DEPTH,
) -> dict:
    """Monodepth2's protocol over images (mean of the per-image errors).  Images without valid
    ground truth are skipped; ``n_images`` counts the rest; ``median_ratio`` is reported when
    median scaling is on."""
    return reduce_errors(
        [
            image_errors(p, g, crop, median_scaling, max_depth)
            for p, g in zip(preds, gts, strict=True)
        ]
    )


# --------------------------------------------------------------------------------------------
# the task
# --------------------------------------------------------------------------------------------


@register_task("depth")
class DepthTask(Task):
    """Monocular depth.  kwargs: num_layers (18), loss ('silog' | 'l1_inv'), crop ('garg' | None),
    median_scaling (False), min_depth / max_depth of the network (0.1 / 100 m)."""

    name = "depth"
    label_keys = ("depth_gt",)
    label_targets = {"depth_gt": "mask"}
    default_alpha = 0.05
    main_metric = "rmse"
    metric_directions = {
        "abs_rel": False,
        "sq_rel": False,
        "rmse": False,
        "rmse_log": False,
        "a1": True,
        "a2": True,
        "a3": True,
    }

    def __init__(
        self,
        num_layers: int = 18,
        loss: str = "silog",
        crop: str | None = "garg",
        median_scaling: bool = False,
        min_depth: float = 0.1,
        max_depth: float = 100.0,
    ):
        if loss not in ("silog", "l1_inv"):
            raise ValueError(f"unknown depth loss {loss!r}; choose silog or l1_inv")
        kwargs = dict(
            num_layers=num_layers,
            loss=loss,
            crop=crop,
            median_scaling=median_scaling,
            min_depth=min_depth,
            max_depth=max_depth,
        )
        super().__init__(DepthNet(num_layers, min_depth, max_depth), kwargs)
        self.loss_kind, self.crop, self.median_scaling = loss, crop, median_scaling
        self.max_depth = max_depth

    def loss(self, outputs: dict, batch: dict) -> Tensor:
        gt = batch["depth_gt"].to(outputs["depth"].device, torch.float32)
        if gt.dim() == 3:
            gt = gt[:, None]
        mask = valid_mask(gt, self.max_depth)
        net = self.network
        terms = []
        for disp in outputs["disp"]:
            if disp.shape[-2:] != gt.shape[-2:]:
                disp = F.interpolate(disp, size=gt.shape[-2:], mode="bilinear", align_corners=False)
            depth = disp_to_depth(disp.float(), net.min_depth, net.max_depth)
            if self.loss_kind == "silog":
                terms.append(silog_loss(depth, gt, mask))
            else:
                terms.append(l1_inv_loss(depth, gt, mask))
        return torch.stack(terms).mean()

    def predict(self, outputs: dict, batch: dict | None = None) -> list[np.ndarray]:
        d = outputs["depth"].detach().float().cpu().numpy()
        return [x[0] for x in d]

    def targets(self, batch: dict) -> list[np.ndarray]:
        gt = batch["depth_gt"]
        gt = gt.detach().float().cpu().numpy() if isinstance(gt, Tensor) else np.asarray(gt)
        if gt.ndim == 4:
            gt = gt[:, 0]
        return list(gt)

    def records(self, predictions: list, targets: list) -> list:
        # per-image errors: evaluation keeps 7 numbers per image, not two depth maps
        return [
            image_errors(p, t, self.crop, self.median_scaling)
            for p, t in zip(predictions, targets, strict=True)
        ]

    def reduce(self, records: list) -> dict:
        return reduce_errors(records)

    def sample_labels(self, sample: dict, **context) -> dict:
        gt = sample.get("depth_gt")
        if gt is None:  # the demo / TuSimple shards: the dense depth (exact for the demo)
            gt = sample["depth"]
        gt = np.where(np.isfinite(gt), gt, 0.0).astype(np.float32)
        return {"depth_gt": torch.from_numpy(gt)[None]}

    def convert_state_dict(self, state_dict: dict) -> dict:
        """Accept this network's keys, or Monodepth2's files merged as
        {"encoder": encoder.pth dict, "depth": depth.pth dict} (see ``load_monodepth2``)."""
        if "encoder" in state_dict and isinstance(state_dict["encoder"], dict):
            return monodepth2_state_dict(state_dict["encoder"], state_dict.get("depth", {}))
        return {k: v for k, v in state_dict.items() if not k.startswith("encoder.encoder.fc.")}


def monodepth2_state_dict(encoder_sd: dict, decoder_sd: dict) -> dict:
    """Merge Monodepth2's ``encoder.pth`` and ``depth.pth`` into ``DepthNet`` keys."""
    out = {"encoder." + k: v for k, v in drop_fc(encoder_sd, "encoder.").items()}
    out.update({"decoder." + k: v for k, v in decoder_sd.items() if isinstance(v, Tensor)})
    return out

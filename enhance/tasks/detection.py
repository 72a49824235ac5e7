"""Object detection: RetinaNet in torchvision's architecture, written in plain torch, and mAP by
pycocotools' COCOeval.

torchvision cannot be installed next to this torch build, so the pieces are re-implemented after
``torchvision.models.detection.retinanet`` (v0.13+ layout) with the same module names:

* ``backbone.body``: a ResNet (conv1 ... layer4, no fc; ResNet-18 by default so it runs on a CPU,
  ResNet-50 for torchvision's weights) returning C3-C5; ``backbone.fpn``: FeaturePyramidNetwork
  (``inner_blocks.i.0`` 1x1 laterals, ``layer_blocks.i.0`` 3x3 outputs, nearest top-down
  upsampling, kaiming-uniform(a=1) init, zero bias) with ``extra_blocks`` LastLevelP6P7(256, 256)
  (``p6``, ``p7``; P6 from P5 as in ``retinanet_resnet50_fpn`` v1): P3-P7, 256 channels.
* ``head.classification_head``: 4 x (3x3 conv + ReLU) (``conv.i.0``), ``cls_logits`` (normal
  std 0.01, bias -log((1 - 0.01) / 0.01)); ``head.regression_head``: 4 x (3x3 conv + ReLU),
  ``bbox_reg`` (normal std 0.01, zero bias).
* anchors: sizes (32, 64, 128, 256, 512) x {2^0, 2^(1/3), 2^(2/3)} (int-truncated as torchvision),
  aspect ratios 0.5, 1, 2, rounded base anchors shifted by the stride of each level.
* matching: IoU >= 0.5 foreground, < 0.4 background, between ignored, low-quality matches allowed
  (each gt keeps its best anchors); classification: sigmoid focal loss (alpha 0.25, gamma 2) summed
  over non-ignored anchors / max(1, foreground); regression: L1 (torchvision's default;
  ``smooth_l1`` with beta 1/9 optional) on BoxCoder(1, 1, 1, 1) offsets of the foreground
  / max(1, foreground); both averaged over images.
* inference: per level sigmoid scores > 0.05, top 1000, decode (dw, dh clamped to log(1000/16)),
  clip to the image, class-wise NMS 0.5 (``batched_nms`` by the coordinate-offset trick, greedy NMS
  in plain torch), the 300 best.
* transform: ImageNet mean / std normalisation, optional resize (torchvision's min 800 / max 1333
  rule, bilinear; off by default so the enhancer's frames go in at their size), zero padding to a
  multiple of 32; boxes come back in input pixels.

State-dict compatibility: with ``norm="frozen"`` (FrozenBatchNorm2d buffers, as torchvision uses
with pretrained weights) ``preset="torchvision-coco"`` (ResNet-50, 91 classes) has exactly
torchvision's ``retinanet_resnet50_fpn`` keys and shapes (34,014,999 parameters, the number
torchvision documents); ``convert_torchvision_keys`` also maps the pre-0.13 key names
(``inner_blocks.i.weight``, ``conv.2i.weight``) that the published COCO checkpoint uses.  With
``norm="batch"`` (training from scratch) the keys are the same plus BatchNorm's
``num_batches_tracked``.  The torchvision COCO head predicts COCO ids; ``class_ids`` maps the
task's classes onto them (``TORCHVISION_COCO_IDS``).
"""

from __future__ import annotations

import contextlib
import io
import math
import re
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .base import ResNetBody, Task, register_task
from .boxes import DEFAULT_CLASSES, KITTI_SIZE, TORCHVISION_COCO_IDS, BoxLabelIndex, ClassMap

BBOX_XFORM_CLIP = math.log(1000.0 / 16)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# --------------------------------------------------------------------------------------------
# box ops
# --------------------------------------------------------------------------------------------


def box_area(boxes: Tensor) -> Tensor:
    return (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])


def box_iou(boxes1: Tensor, boxes2: Tensor) -> Tensor:
    """Pairwise IoU (N x M) of xyxy boxes (torchvision.ops.box_iou)."""
    area1, area2 = box_area(boxes1), box_area(boxes2)
    lt = torch.max(boxes1[:, None, :2], boxes2[:, :2])
    rb = torch.min(boxes1[:, None, 2:], boxes2[:, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    return inter / (area1[:, None] + area2 - inter)


def clip_boxes_to_image(boxes: Tensor, size: tuple[int, int]) -> Tensor:
    h, w = size
    x = boxes[..., 0::2].clamp(min=0, max=w)
    y = boxes[..., 1::2].clamp(min=0, max=h)
    return torch.stack((x, y), dim=-1).reshape(boxes.shape)


def nms(boxes: Tensor, scores: Tensor, iou_threshold: float, max_keep: int | None = None):
    """Greedy NMS: indices of the kept boxes by decreasing score; a box is dropped when its IoU
    with a kept, higher-scoring box exceeds ``iou_threshold`` (torchvision.ops.nms).
    ``max_keep`` stops after that many (the result is the same prefix)."""
    order = scores.argsort(descending=True)
    keep = []
    while order.numel() > 0:
        i = order[0]
        keep.append(i)
        if order.numel() == 1 or (max_keep is not None and len(keep) >= max_keep):
            break
        ious = box_iou(boxes[i][None], boxes[order[1:]])[0]
        order = order[1:][ious <= iou_threshold]
    if not keep:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    return torch.stack(keep).to(torch.int64)


def batched_nms(boxes, scores, idxs, iou_threshold: float, max_keep: int | None = None):
    """Class-wise NMS by offsetting each class's boxes (torchvision's coordinate trick)."""
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    offsets = idxs.to(boxes) * (boxes.max() + 1)
    return nms(boxes + offsets[:, None], scores, iou_threshold, max_keep)


class BoxCoder:
    """torchvision.models.detection._utils.BoxCoder (weights (1, 1, 1, 1) for RetinaNet)."""

    def __init__(self, weights=(1.0, 1.0, 1.0, 1.0), bbox_xform_clip: float = BBOX_XFORM_CLIP):
        self.weights = weights
        self.bbox_xform_clip = bbox_xform_clip

    def encode_single(self, reference_boxes: Tensor, proposals: Tensor) -> Tensor:
        wx, wy, ww, wh = self.weights
        ex_w = proposals[:, 2] - proposals[:, 0]
        ex_h = proposals[:, 3] - proposals[:, 1]
        ex_x = proposals[:, 0] + 0.5 * ex_w
        ex_y = proposals[:, 1] + 0.5 * ex_h
        gt_w = reference_boxes[:, 2] - reference_boxes[:, 0]
        gt_h = reference_boxes[:, 3] - reference_boxes[:, 1]
        gt_x = reference_boxes[:, 0] + 0.5 * gt_w
        gt_y = reference_boxes[:, 1] + 0.5 * gt_h
        return torch.stack(
            (
                wx * (gt_x - ex_x) / ex_w,
                wy * (gt_y - ex_y) / ex_h,
                ww * torch.log(gt_w / ex_w),
                wh * torch.log(gt_h / ex_h),
            ),
            dim=1,
        )

    def decode_single(self, rel_codes: Tensor, boxes: Tensor) -> Tensor:
        boxes = boxes.to(rel_codes.dtype)
        widths = boxes[:, 2] - boxes[:, 0]
        heights = boxes[:, 3] - boxes[:, 1]
        ctr_x = boxes[:, 0] + 0.5 * widths
        ctr_y = boxes[:, 1] + 0.5 * heights
        wx, wy, ww, wh = self.weights
        dx = rel_codes[:, 0::4] / wx
        dy = rel_codes[:, 1::4] / wy
        dw = (rel_codes[:, 2::4] / ww).clamp(max=self.bbox_xform_clip)
        dh = (rel_codes[:, 3::4] / wh).clamp(max=self.bbox_xform_clip)
        px = dx * widths[:, None] + ctr_x[:, None]
        py = dy * heights[:, None] + ctr_y[:, None]
        pw = torch.exp(dw) * widths[:, None]
        ph = torch.exp(dh) * heights[:, None]
        out = torch.stack((px - 0.5 * pw, py - 0.5 * ph, px + 0.5 * pw, py + 0.5 * ph), dim=2)
        return out.flatten(1)


class Matcher:
    """torchvision's Matcher: per anchor the best gt index, -1 below ``low``, -2 between."""

    BELOW_LOW_THRESHOLD = -1
    BETWEEN_THRESHOLDS = -2

    def __init__(self, high: float = 0.5, low: float = 0.4, allow_low_quality_matches=True):
        self.high, self.low, self.allow_low = high, low, allow_low_quality_matches

    def __call__(self, quality: Tensor) -> Tensor:
        matched_vals, matches = quality.max(dim=0)
        all_matches = matches.clone() if self.allow_low else None
        below = matched_vals < self.low
        between = (matched_vals >= self.low) & (matched_vals < self.high)
        matches[below] = self.BELOW_LOW_THRESHOLD
        matches[between] = self.BETWEEN_THRESHOLDS
        if self.allow_low:
            best_per_gt, _ = quality.max(dim=1)
            pairs = torch.where(quality == best_per_gt[:, None])
            matches[pairs[1]] = all_matches[pairs[1]]
        return matches


def sigmoid_focal_loss(inputs: Tensor, targets: Tensor, alpha=0.25, gamma=2.0, reduction="sum"):
    """torchvision.ops.sigmoid_focal_loss."""
    p = torch.sigmoid(inputs)
    ce = F.binary_cross_entropy_with_logits(inputs, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * ((1 - p_t) ** gamma)
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    return loss


class AnchorGenerator:
    """torchvision's AnchorGenerator: per level, per location, ratio-major then scale anchors."""

    def __init__(self, sizes: Sequence[Sequence[int]], aspect_ratios: Sequence[Sequence[float]]):
        self.sizes, self.aspect_ratios = sizes, aspect_ratios
        self.cell_anchors = [
            self.generate_anchors(s, a) for s, a in zip(sizes, aspect_ratios, strict=True)
        ]
        self._cache: dict = {}

    @staticmethod
    def generate_anchors(scales, aspect_ratios) -> Tensor:
        scales = torch.as_tensor(scales, dtype=torch.float32)
        ar = torch.as_tensor(aspect_ratios, dtype=torch.float32)
        h_ratios = torch.sqrt(ar)
        w_ratios = 1 / h_ratios
        ws = (w_ratios[:, None] * scales[None, :]).view(-1)
        hs = (h_ratios[:, None] * scales[None, :]).view(-1)
        return (torch.stack([-ws, -hs, ws, hs], dim=1) / 2).round()

    def num_anchors_per_location(self) -> list[int]:
        return [len(s) * len(a) for s, a in zip(self.sizes, self.aspect_ratios, strict=True)]

    def __call__(self, image_size: tuple[int, int], grid_sizes, device, dtype) -> Tensor:
        key = (tuple(image_size), tuple(tuple(g) for g in grid_sizes), str(device), dtype)
        if key not in self._cache:
            out = []
            for (gh, gw), base in zip(grid_sizes, self.cell_anchors, strict=True):
                sh, sw = image_size[0] // gh, image_size[1] // gw
                shifts_x = torch.arange(0, gw, dtype=torch.int32, device=device) * sw
                shifts_y = torch.arange(0, gh, dtype=torch.int32, device=device) * sh
                sy, sx = torch.meshgrid(shifts_y, shifts_x, indexing="ij")
                sx, sy = sx.reshape(-1), sy.reshape(-1)
                shifts = torch.stack((sx, sy, sx, sy), dim=1)
                base = base.to(device)
                out.append((shifts.view(-1, 1, 4) + base.view(1, -1, 4)).reshape(-1, 4))
            self._cache = {key: torch.cat(out).to(dtype)}
        return self._cache[key]


def default_anchor_sizes(base: Sequence[int] = (32, 64, 128, 256, 512)):
    return tuple((x, int(x * 2 ** (1.0 / 3)), int(x * 2 ** (2.0 / 3))) for x in base)


# --------------------------------------------------------------------------------------------
# modules (torchvision names)
# --------------------------------------------------------------------------------------------


class LastLevelP6P7(nn.Module):
    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.p6 = nn.Conv2d(in_channels, out_channels, 3, 2, 1)
        self.p7 = nn.Conv2d(out_channels, out_channels, 3, 2, 1)
        for m in (self.p6, self.p7):
            nn.init.kaiming_uniform_(m.weight, a=1)
            nn.init.constant_(m.bias, 0)
        self.use_P5 = in_channels == out_channels

    def forward(self, p: list[Tensor], c: list[Tensor]) -> list[Tensor]:
        x = p[-1] if self.use_P5 else c[-1]
        p6 = self.p6(x)
        p7 = self.p7(F.relu(p6))
        return p + [p6, p7]


class FeaturePyramidNetwork(nn.Module):
    def __init__(self, in_channels_list: Sequence[int], out_channels: int, extra_blocks=None):
        super().__init__()
        self.inner_blocks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(c, out_channels, 1)) for c in in_channels_list
        )
        self.layer_blocks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(out_channels, out_channels, 3, padding=1))
            for _ in in_channels_list
        )
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_uniform_(m.weight, a=1)
                nn.init.constant_(m.bias, 0)
        self.extra_blocks = extra_blocks

    def forward(self, x: list[Tensor]) -> list[Tensor]:
        last_inner = self.inner_blocks[-1](x[-1])
        results = [self.layer_blocks[-1](last_inner)]
        for idx in range(len(x) - 2, -1, -1):
            lateral = self.inner_blocks[idx](x[idx])
            top_down = F.interpolate(last_inner, size=lateral.shape[-2:], mode="nearest")
            last_inner = lateral + top_down
            results.insert(0, self.layer_blocks[idx](last_inner))
        if self.extra_blocks is not None:
            results = self.extra_blocks(results, x)
        return results


class BackboneWithFPN(nn.Module):
    def __init__(self, depth: int = 18, norm: str = "batch", out_channels: int = 256):
        super().__init__()
        self.body = ResNetBody(depth, norm)
        in_list = self.body.channels[2:]  # returned layers 2, 3, 4
        self.fpn = FeaturePyramidNetwork(
            in_list, out_channels, LastLevelP6P7(out_channels, out_channels)
        )
        self.out_channels = out_channels

    def forward(self, x: Tensor) -> list[Tensor]:
        return self.fpn(self.body(x)[2:])


def _tower(channels: int) -> nn.Sequential:
    return nn.Sequential(
        *[
            nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(inplace=True))
            for _ in range(4)
        ]
    )


def _flatten_level(t: Tensor, k: int) -> Tensor:
    n, _, h, w = t.shape
    return t.view(n, -1, k, h, w).permute(0, 3, 4, 1, 2).reshape(n, -1, k)


class RetinaNetClassificationHead(nn.Module):
    def __init__(self, in_channels: int, num_anchors: int, num_classes: int, prior=0.01):
        super().__init__()
        self.conv = _tower(in_channels)
        for m in self.conv.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, std=0.01)
                nn.init.constant_(m.bias, 0)
        self.cls_logits = nn.Conv2d(in_channels, num_anchors * num_classes, 3, padding=1)
        nn.init.normal_(self.cls_logits.weight, std=0.01)
        nn.init.constant_(self.cls_logits.bias, -math.log((1 - prior) / prior))
        self.num_classes, self.num_anchors = num_classes, num_anchors

    def forward(self, x: list[Tensor]) -> tuple[Tensor, Tensor]:
        """(logits N x sum(HWA) x K, the tower output of the first (finest) level)."""
        out, first = [], None
        for f in x:
            t = self.conv(f)
            if first is None:
                first = t
            out.append(_flatten_level(self.cls_logits(t), self.num_classes))
        return torch.cat(out, dim=1), first


class RetinaNetRegressionHead(nn.Module):
    def __init__(self, in_channels: int, num_anchors: int):
        super().__init__()
        self.conv = _tower(in_channels)
        self.bbox_reg = nn.Conv2d(in_channels, num_anchors * 4, 3, padding=1)
        nn.init.normal_(self.bbox_reg.weight, std=0.01)
        nn.init.zeros_(self.bbox_reg.bias)
        for m in self.conv.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.normal_(m.weight, std=0.01)
                nn.init.zeros_(m.bias)

    def forward(self, x: list[Tensor]) -> Tensor:
        return torch.cat([_flatten_level(self.bbox_reg(self.conv(f)), 4) for f in x], dim=1)


class RetinaNetHead(nn.Module):
    def __init__(self, in_channels: int, num_anchors: int, num_classes: int):
        super().__init__()
        self.classification_head = RetinaNetClassificationHead(
            in_channels, num_anchors, num_classes
        )
        self.regression_head = RetinaNetRegressionHead(in_channels, num_anchors)

    def forward(self, x: list[Tensor]) -> dict:
        logits, first = self.classification_head(x)
        return {"cls_logits": logits, "bbox_regression": self.regression_head(x), "tower": first}


class RetinaNet(nn.Module):
    """``forward(images in [0, 1])`` -> dict of head outputs, anchors, sizes and ``features``
    (f_ht_last: the classification tower's last conv + ReLU on P3).  Losses and post-processing
    live in :class:`DetectionTask` (they need the targets / thresholds, not the weights)."""

    def __init__(
        self,
        num_classes: int,
        backbone: int = 18,
        norm: str = "batch",
        fpn_channels: int = 256,
        anchor_sizes: Sequence[int] = (32, 64, 128, 256, 512),
        min_size: int | None = None,
        max_size: int = 1333,
        size_divisible: int = 32,
    ):
        super().__init__()
        self.backbone = BackboneWithFPN(backbone, norm, fpn_channels)
        sizes = default_anchor_sizes(anchor_sizes)
        self.anchor_generator = AnchorGenerator(sizes, ((0.5, 1.0, 2.0),) * len(sizes))
        na = self.anchor_generator.num_anchors_per_location()[0]
        self.head = RetinaNetHead(fpn_channels, na, num_classes)
        self.num_classes = num_classes
        self.min_size, self.max_size, self.size_divisible = min_size, max_size, size_divisible
        self.feature_channels = fpn_channels
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), False)

    def transform(self, images: Tensor) -> tuple[Tensor, tuple[int, int], tuple[float, float]]:
        x = (images - self.image_mean.to(images.dtype)) / self.image_std.to(images.dtype)
        h, w = x.shape[-2:]
        ratio = (1.0, 1.0)
        if self.min_size is not None:
            scale = min(self.min_size / min(h, w), self.max_size / max(h, w))
            x = F.interpolate(
                x,
                scale_factor=scale,
                mode="bilinear",
                recompute_scale_factor=True,
                align_corners=False,
            )
            ratio = (x.shape[-2] / h, x.shape[-1] / w)
        size = (int(x.shape[-2]), int(x.shape[-1]))
        d = self.size_divisible
        ph, pw = (-size[0]) % d, (-size[1]) % d
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph))
        return x, size, ratio

    def forward(self, images: Tensor) -> dict:
        x, size, ratio = self.transform(images)
        feats = self.backbone(x)
        out = self.head(feats)
        grid = [tuple(f.shape[-2:]) for f in feats]
        anchors = self.anchor_generator(tuple(x.shape[-2:]), grid, x.device, x.dtype)
        na = self.anchor_generator.num_anchors_per_location()
        out.update(
            anchors=anchors,
            num_anchors_per_level=[h * w * a for (h, w), a in zip(grid, na, strict=True)],
            image_size=size,
            ratio=ratio,
            input_size=tuple(images.shape[-2:]),
            features=out.pop("tower"),
        )
        return out


def convert_torchvision_keys(state_dict: dict) -> dict:
    """torchvision < 0.13 RetinaNet keys -> the current layout (what torchvision's own
    ``_load_from_state_dict`` hooks do): FPN ``inner_blocks.i.w`` -> ``inner_blocks.i.0.w``, head
    ``conv.{2i}.w`` -> ``conv.{i}.0.w``; drops ``num_batches_tracked`` only if absent elsewhere."""
    out = {}
    for k, v in state_dict.items():
        k2 = re.sub(r"(fpn\.(?:inner|layer)_blocks\.\d+)\.(weight|bias)$", r"\1.0.\2", k)
        m = re.match(r"(.*(?:classification|regression)_head\.conv\.)(\d+)\.(weight|bias)$", k2)
        if m:
            k2 = f"{m.group(1)}{int(m.group(2)) // 2}.0.{m.group(3)}"
        out[k2] = v
    return out


# --------------------------------------------------------------------------------------------
# mAP (pycocotools)
# --------------------------------------------------------------------------------------------


def coco_map(predictions: list[dict], targets: list[dict], num_classes: int) -> dict:
    """COCO-style mAP with pycocotools' COCOeval (bbox, maxDets 100).

    predictions: per image {"boxes" (n x 4 xyxy), "scores", "labels" (class indices)};
    targets: per image {"boxes", "labels", "iscrowd"}.  Returns map (AP@[.5:.95]), map50, map75,
    map_small / medium / large (-1 where COCOeval has nothing to average, e.g. no gt of a size),
    and counts.  Without any detection every AP is 0.
    """
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns, dets = [], [], []
    for i, t in enumerate(targets):
        images.append({"id": i + 1})
        boxes = np.asarray(t["boxes"], np.float64).reshape(-1, 4)
        crowd = np.asarray(t.get("iscrowd", np.zeros(len(boxes), bool)), bool).reshape(-1)
        for b, c, z in zip(boxes, np.asarray(t["labels"]).reshape(-1), crowd, strict=True):
            w, h = float(b[2] - b[0]), float(b[3] - b[1])
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": i + 1,
                    "category_id": int(c) + 1,
                    "bbox": [float(b[0]), float(b[1]), w, h],
                    "area": w * h,
                    "iscrowd": int(z),
                }
            )
    for i, p in enumerate(predictions):
        boxes = np.asarray(p["boxes"], np.float64).reshape(-1, 4)
        for b, s, c in zip(
            boxes,
            np.asarray(p["scores"]).reshape(-1),
            np.asarray(p["labels"]).reshape(-1),
            strict=True,
        ):
            dets.append(
                {
                    "image_id": i + 1,
                    "category_id": int(c) + 1,
                    "score": float(s),
                    "bbox": [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])],
                }
            )
    n_gt = sum(1 for a in anns if not a["iscrowd"])
    keys = ("map", "map50", "map75", "map_small", "map_medium", "map_large")
    out = {"n_images": len(targets), "n_gt": n_gt, "n_det": len(dets)}
    if n_gt == 0:
        return {**dict.fromkeys(keys, float("nan")), **out}
    if not dets:
        return {**dict.fromkeys(keys, 0.0), **out}
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {
            "images": images,
            "annotations": anns,
            "categories": [{"id": c + 1, "name": str(c)} for c in range(num_classes)],
        }
        gt.createIndex()
        dt = gt.loadRes(dets)
        ev = COCOeval(gt, dt, "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    stats = [float(s) for s in ev.stats[:6]]
    return {**dict(zip(keys, stats, strict=True)), **out}


# --------------------------------------------------------------------------------------------
# the task
# --------------------------------------------------------------------------------------------

PRESETS = {
    "torchvision-coco": dict(
        backbone=50, norm="frozen", num_classes=91, coco_ids=True, min_size=800, max_size=1333
    ),
}


@register_task("detection")
class DetectionTask(Task):
    """RetinaNet detection.  kwargs: backbone (18 | 34 | 50), classes (names), num_classes
    (network outputs; default len(classes)), coco_ids (map classes to torchvision's COCO ids),
    norm ('batch' | 'frozen'), fpn_channels (256), anchor_sizes, min_size / max_size (resize;
    None = keep the input size), score_thresh (0.05), nms_thresh (0.5), detections_per_img
    (300), topk_candidates (1000), box_loss ('l1' | 'smooth_l1'), preset ('torchvision-coco')."""

    name = "detection"
    label_keys = ("boxes",)
    label_targets = {"boxes": "boxes"}
    default_alpha = 0.002
    main_metric = "map"
    metric_directions = {"map": True, "map50": True, "map75": True}

    def __init__(
        self,
        backbone: int = 18,
        classes: Sequence[str] = DEFAULT_CLASSES,
        num_classes: int | None = None,
        coco_ids: bool = False,
        norm: str = "batch",
        fpn_channels: int = 256,
        anchor_sizes: Sequence[int] = (32, 64, 128, 256, 512),
        min_size: int | None = None,
        max_size: int = 1333,
        score_thresh: float = 0.05,
        nms_thresh: float = 0.5,
        detections_per_img: int = 300,
        topk_candidates: int = 1000,
        box_loss: str = "l1",
        preset: str | None = None,
        default_size: Sequence[int] = KITTI_SIZE,
    ):
        args = dict(
            backbone=backbone,
            classes=list(classes),
            num_classes=num_classes,
            coco_ids=coco_ids,
            norm=norm,
            fpn_channels=fpn_channels,
            anchor_sizes=list(anchor_sizes),
            min_size=min_size,
            max_size=max_size,
            score_thresh=score_thresh,
            nms_thresh=nms_thresh,
            detections_per_img=detections_per_img,
            topk_candidates=topk_candidates,
            box_loss=box_loss,
            preset=None,
            default_size=list(default_size),
        )
        if preset is not None:
            if preset not in PRESETS:
                raise ValueError(f"unknown preset {preset!r}; choose {', '.join(PRESETS)}")
            args.update(PRESETS[preset])
        if args["box_loss"] not in ("l1", "smooth_l1"):
            raise ValueError("box_loss must be l1 or smooth_l1")
        self.class_map = ClassMap(args["classes"])
        if args["coco_ids"]:
            missing = [c for c in self.class_map.classes if c not in TORCHVISION_COCO_IDS]
            if missing:
                raise ValueError(f"classes without a torchvision COCO id: {missing}")
            ids = [TORCHVISION_COCO_IDS[c] for c in self.class_map.classes]
        else:
            ids = list(range(len(self.class_map)))
        nc = args["num_classes"] or max(ids) + 1
        if max(ids) >= nc:
            raise ValueError(f"num_classes {nc} too small for class ids {ids}")
        net = RetinaNet(
            nc,
            args["backbone"],
            args["norm"],
            args["fpn_channels"],
            args["anchor_sizes"],
            args["min_size"],
            args["max_size"],
        )
        super().__init__(net, args)
        self.class_ids = torch.tensor(ids, dtype=torch.int64)
        inv = torch.full((nc,), -1, dtype=torch.int64)
        inv[self.class_ids] = torch.arange(len(ids))
        self.inverse_ids = inv
        self.box_coder = BoxCoder()
        self.matcher = Matcher(0.5, 0.4, True)
        self.score_thresh, self.nms_thresh = score_thresh, nms_thresh
        self.detections_per_img, self.topk_candidates = detections_per_img, topk_candidates
        self.box_loss_kind = args["box_loss"]
        self.default_size = tuple(args["default_size"])
        self.last_loss_parts: dict = {}

    # -- loss -------------------------------------------------------------------------------
    def _net_targets(self, batch: dict, outputs: dict, device) -> list[tuple[Tensor, Tensor]]:
        ry, rx = outputs["ratio"]
        scale = torch.tensor([rx, ry, rx, ry], device=device)
        out = []
        for t in batch["boxes"]:
            boxes = t["boxes"].to(device, torch.float32).reshape(-1, 4)
            labels = t["labels"].to(device).reshape(-1)
            keep = labels >= 0
            if "iscrowd" in t:
                keep &= ~t["iscrowd"].to(device).reshape(-1).bool()
            boxes, labels = boxes[keep] * scale, labels[keep]
            out.append((boxes, self.class_ids.to(device)[labels]))
        return out

    def loss(self, outputs: dict, batch: dict) -> Tensor:
        cls_logits, bbox_reg = outputs["cls_logits"], outputs["bbox_regression"]
        anchors = outputs["anchors"]
        targets = self._net_targets(batch, outputs, cls_logits.device)
        if len(targets) != cls_logits.shape[0]:
            raise ValueError(f"{len(targets)} box targets for {cls_logits.shape[0]} images")
        cls_losses, reg_losses = [], []
        for (boxes, labels), logits, reg in zip(targets, cls_logits, bbox_reg, strict=True):
            if boxes.numel() == 0:
                matched = torch.full(
                    (anchors.shape[0],), -1, dtype=torch.int64, device=anchors.device
                )
            else:
                matched = self.matcher(box_iou(boxes, anchors))
            fg = matched >= 0
            n_fg = int(fg.sum())
            gt_cls = torch.zeros_like(logits)
            gt_cls[fg, labels[matched[fg]]] = 1.0
            valid = matched != Matcher.BETWEEN_THRESHOLDS
            cls_losses.append(
                sigmoid_focal_loss(logits[valid].float(), gt_cls[valid].float()) / max(1, n_fg)
            )
            if n_fg:
                target_reg = self.box_coder.encode_single(boxes[matched[fg]], anchors[fg])
                pred = reg[fg].float()
                if self.box_loss_kind == "l1":
                    r = F.l1_loss(pred, target_reg, reduction="sum")
                else:
                    r = F.smooth_l1_loss(pred, target_reg, reduction="sum", beta=1.0 / 9)
                reg_losses.append(r / max(1, n_fg))
            else:
                reg_losses.append(reg.sum() * 0.0)
        cls_l = torch.stack(cls_losses).sum() / len(targets)
        reg_l = torch.stack(reg_losses).sum() / max(1, len(targets))
        self.last_loss_parts = {
            "classification": float(cls_l.detach()),
            "bbox_regression": float(reg_l.detach()),
        }
        return cls_l + reg_l

    # -- inference --------------------------------------------------------------------------
    def predict(self, outputs: dict, batch: dict | None = None) -> list[dict]:
        cls_logits = outputs["cls_logits"].detach().float()
        bbox_reg = outputs["bbox_regression"].detach().float()
        anchors = outputs["anchors"].float()
        split = outputs["num_anchors_per_level"]
        ry, rx = outputs["ratio"]
        results = []
        inv = self.inverse_ids.to(cls_logits.device)
        for logits_i, reg_i in zip(cls_logits, bbox_reg, strict=True):
            boxes_all, scores_all, labels_all = [], [], []
            for lg, rg, an in zip(
                logits_i.split(split), reg_i.split(split), anchors.split(split), strict=True
            ):
                k = lg.shape[-1]
                scores = torch.sigmoid(lg).flatten()
                keep = scores > self.score_thresh
                scores = scores[keep]
                idx = torch.where(keep)[0]
                scores, order = scores.topk(min(self.topk_candidates, idx.numel()))
                idx = idx[order]
                a_idx = torch.div(idx, k, rounding_mode="floor")
                labels = idx % k
                boxes = self.box_coder.decode_single(rg[a_idx], an[a_idx])
                boxes_all.append(clip_boxes_to_image(boxes, outputs["image_size"]))
                scores_all.append(scores)
                labels_all.append(labels)
            boxes = torch.cat(boxes_all)
            scores = torch.cat(scores_all)
            labels = torch.cat(labels_all)
            keep = batched_nms(boxes, scores, labels, self.nms_thresh, self.detections_per_img)
            keep = keep[: self.detections_per_img]
            boxes, scores, labels = boxes[keep], scores[keep], inv[labels[keep]]
            boxes = boxes / torch.tensor([rx, ry, rx, ry], device=boxes.device)
            known = labels >= 0
            results.append(
                {
                    "boxes": boxes[known].cpu().numpy(),
                    "scores": scores[known].cpu().numpy(),
                    "labels": labels[known].cpu().numpy(),
                }
            )
        return results

    def targets(self, batch: dict) -> list[dict]:
        return [
            {
                "boxes": t["boxes"].cpu().numpy().reshape(-1, 4),
                "labels": t["labels"].cpu().numpy().reshape(-1),
                "iscrowd": t.get("iscrowd", torch.zeros(len(t["labels"]), dtype=torch.bool))
                .cpu()
                .numpy()
                .reshape(-1),
            }
            for t in batch["boxes"]
        ]

    def reduce(self, records: list) -> dict:
        return self.score([r[0] for r in records], [r[1] for r in records])

    def score(self, predictions: list, targets: list) -> dict:
        # unknown-class gt (label -1) never reach here: ClassMap.target drops them
        return coco_map(predictions, targets, len(self.class_map))

    # -- data -------------------------------------------------------------------------------
    NEEDS_BOXES = (
        "the detection task needs box labels: pass --boxes / boxes=BoxLabelIndex(...) (a KITTI "
        "label_2 folder, a VOC XML folder or a COCO JSON); the shards hold none"
    )

    def has_labels(self, source: str, boxes: BoxLabelIndex | None = None, **context) -> bool:
        """Whether ``source`` has box labels (shard frames without any are skipped)."""
        if boxes is None:
            raise ValueError(self.NEEDS_BOXES)
        return boxes.lookup(source) is not None

    def sample_labels(self, sample: dict, boxes: BoxLabelIndex | None = None, **context) -> dict:
        if boxes is None:
            raise ValueError(self.NEEDS_BOXES)
        h, w = sample["clean"].shape[:2]
        lab = boxes.lookup(sample["source"], (w, h))
        if lab is None:
            raise KeyError(f"no box labels for {sample['source']}")
        return {"boxes": self.class_map.target(lab)}

    def convert_state_dict(self, state_dict: dict) -> dict:
        return convert_torchvision_keys(state_dict)

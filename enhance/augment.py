"""One crop-and-flip augmentation that moves images and their labels together (after
albumentations' ``DualTransform``).

:meth:`CropFlip.get_params` draws a crop window and flips from a NumPy generator (the datasets
seed it from (seed, epoch, index), so a sample's draw is a function of those only); the
``apply*`` methods move each kind of target by the same :class:`Window`:

* ``apply``: an image array, H x W (x C);
* ``apply_to_mask``: a ... x H x W tensor, e.g. a depth map: cut and flipped, never resampled, so
  every pixel keeps its value (nearest) and invalid pixels (0) stay invalid;
* ``apply_to_lanes``: TuSimple lanes, L x R x per h_sample row with the rows' y (R, -2 =
  padding): y and x shift into the window, a row outside it becomes padding (y -2, every lane
  -2 there) so R stays, an x outside it becomes -2 (TuSimple's "no point"), a horizontal flip
  maps x -> w - 1 - x (a vertical flip y -> h - 1 - y, rows kept in place);
* ``apply_to_boxes``: a dict of n x 4 xyxy pixel ``boxes`` and per-box entries (``labels``,
  ``iscrowd``): shifted, clipped to the window, those left under 1 px wide or high dropped (with
  their entries), flipped as x1' = w - x2, x2' = w - x1 (y likewise).

:func:`apply_to_labels` moves a task's labels by the kinds the task declares
(``Task.label_targets``): ``mask``, ``lanes``, ``boxes``, and ``width``, an image width a label
records (the lanes' ``image_width``, px), which becomes the window's.  A window equal to the
whole frame leaves every label as stored (only the flips act), so full-frame items are what they
were before crops existed.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

INVALID = -2  # TuSimple's "no point" (lanes) and "padding" (h_samples)


def crop_size(crop: int | tuple[int, int] | None) -> tuple[int, int] | None:
    """(h, w) px of a ``crop`` option: an int = square, (h, w) as is; None or 0 = full frames."""
    if crop is None or crop == 0:
        return None
    if isinstance(crop, int):
        return crop, crop
    h, w = crop
    return int(h), int(w)


@dataclass(frozen=True)
class Window:
    """One draw: the window's top-left (y, x) and size (height, width) in the frame, px, whether
    it is smaller than the frame, and the flips."""

    y: int
    x: int
    height: int
    width: int
    cropped: bool
    hflip: bool
    vflip: bool


class CropFlip:
    """Random crops of ``crop`` (h, w) px (None = the full frame) and flips: horizontal with
    ``hflip``, vertical with ``vflip``, each with p = 0.5."""

    def __init__(self, crop: tuple[int, int] | None, hflip: bool, vflip: bool):
        self.crop, self.hflip, self.vflip = crop, hflip, vflip

    @property
    def active(self) -> bool:
        """Whether it changes anything (else the datasets skip the draw)."""
        return self.crop is not None or self.hflip or self.vflip

    def get_params(self, rng: np.random.Generator, shape: tuple[int, ...]) -> Window:
        """The window and flips for a frame of ``shape`` (H, W, ...): the crop's y then x, then
        one draw per enabled flip (horizontal first)."""
        h, w = int(shape[0]), int(shape[1])
        y = x = 0
        ch, cw = h, w
        if self.crop is not None:
            ch, cw = self.crop
            if ch > h or cw > w:
                raise ValueError(f"crop {ch}x{cw} larger than the {h}x{w} frames")
            y = int(rng.integers(0, h - ch + 1))
            x = int(rng.integers(0, w - cw + 1))
        hflip = bool(self.hflip and rng.random() < 0.5)
        vflip = bool(self.vflip and rng.random() < 0.5)
        return Window(y, x, ch, cw, (ch, cw) != (h, w), hflip, vflip)

    @staticmethod
    def apply(img: np.ndarray, p: Window) -> np.ndarray:
        """An H x W (x C) image array in the window (a view)."""
        img = img[p.y : p.y + p.height, p.x : p.x + p.width]
        if p.hflip:
            img = img[:, ::-1]
        if p.vflip:
            img = img[::-1]
        return img

    @staticmethod
    def apply_to_mask(mask: Tensor, p: Window) -> Tensor:
        """A ... x H x W tensor (a depth map: metres, 0 = none) in the window, unresampled."""
        mask = mask[..., p.y : p.y + p.height, p.x : p.x + p.width]
        if p.hflip:
            mask = mask.flip(-1)
        if p.vflip:
            mask = mask.flip(-2)
        return mask

    @staticmethod
    def apply_to_lanes(lanes: Tensor, rows: Tensor, p: Window) -> tuple[Tensor, Tensor]:
        """(lanes, rows) in the window: L x R lane x (px, -2 = none) at the R rows' y (px,
        -2 = padding)."""
        if p.cropped:
            y = rows - p.y
            keep = (rows >= 0) & (y >= 0) & (y < p.height)
            rows = torch.where(keep, y, torch.full_like(rows, INVALID))
            x = lanes - p.x
            inside = (lanes >= 0) & keep[None] & (x >= 0) & (x < p.width)
            lanes = torch.where(inside, x, torch.full_like(lanes, INVALID))
        if p.hflip:
            lanes = torch.where(lanes >= 0, p.width - 1 - lanes, lanes)
        if p.vflip:
            rows = torch.where(rows >= 0, p.height - 1 - rows, rows)
        return lanes, rows

    @staticmethod
    def apply_to_boxes(target: dict, p: Window) -> dict:
        """A box target (``boxes`` n x 4 xyxy px, per-box ``labels``, ``iscrowd``) in the window."""
        out = dict(target)
        boxes = target["boxes"]
        if p.cropped:
            shift = boxes.new_tensor([p.x, p.y, p.x, p.y])
            top = boxes.new_tensor([p.width, p.height, p.width, p.height])
            boxes = torch.minimum(torch.clamp(boxes - shift, min=0), top)
            keep = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
            n = len(keep)
            for key, v in target.items():
                if isinstance(v, Tensor) and v.ndim and len(v) == n:
                    out[key] = v[keep]
            boxes = boxes[keep]
        if p.hflip or p.vflip:
            flipped = boxes.clone()
            if p.hflip:
                flipped[:, [0, 2]] = p.width - boxes[:, [2, 0]]
            if p.vflip:
                flipped[:, [1, 3]] = p.height - boxes[:, [3, 1]]
            boxes = flipped
        out["boxes"] = boxes
        return out


def apply_to_labels(labels: dict, kinds: Mapping[str, str], p: Window) -> dict:
    """``labels`` moved by ``p``: each key of ``kinds`` through its kind's method (``mask``,
    ``lanes`` (with the rows in ``labels["h_samples"]``), ``boxes``), or set to the window's
    width (``width``); other keys as they are."""
    out = dict(labels)
    for key, kind in kinds.items():
        if kind == "mask":
            out[key] = CropFlip.apply_to_mask(labels[key], p)
        elif kind == "lanes":
            out[key], out["h_samples"] = CropFlip.apply_to_lanes(
                labels[key], labels["h_samples"], p
            )
        elif kind == "boxes":
            out[key] = CropFlip.apply_to_boxes(labels[key], p)
        elif kind == "width":
            out[key] = p.width
        else:
            raise ValueError(f"label {key!r}: unknown target kind {kind!r}")
    return out

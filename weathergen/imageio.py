"""Image reading, resizing and atomic writing with errors that name the file."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from runkit.atomicio import atomic_write_bytes
from weathergen.errors import DatasetError

MIN_SIDE = 8  # px (the CLIs' smallest size): a 1 x 1 or 4 x 3 input holds no scene to degrade


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as uint8 RGB (H x W x 3); raise DatasetError naming the file (also
    for an image under :data:`MIN_SIDE` px a side)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(str(path), "file not found")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise DatasetError(str(path), "not a readable image (corrupt or unsupported format)")
    if min(img.shape[:2]) < MIN_SIDE:
        h, w = img.shape[:2]
        raise DatasetError(str(path), f"{w} x {h} px, under {MIN_SIDE} px a side: not a frame")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_png(path: str | os.PathLike, scale: float = 256.0) -> np.ndarray:
    """Read a 16-bit depth PNG (KITTI convention: metres * ``scale``; 0 = none) as float32 m."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(str(path), "file not found")
    raw = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if raw is None:
        raise DatasetError(str(path), "not a readable depth image")
    return raw.astype(np.float32) / np.float32(scale)


def resize_rgb(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an RGB image to ``size`` = (width, height) (area filter down, linear up)."""
    w, h = size
    if image.shape[1] == w and image.shape[0] == h:
        return image
    shrink = image.shape[1] > w and image.shape[0] > h
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interp)


def write_png(path: str | os.PathLike, image_rgb: np.ndarray, level: int | None = None) -> None:
    """Write an RGB image (uint8, or uint16 for a 16-bit PNG) as PNG atomically (temporary name,
    then rename); ``level``: the zlib compression level 0-9 (None: OpenCV's default, 1: ~3x
    faster, files ~10 % larger).  OSError naming the file when encoding fails."""
    path = Path(path)
    params = [] if level is None else [cv2.IMWRITE_PNG_COMPRESSION, int(level)]
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, buf.tobytes())

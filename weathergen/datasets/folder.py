"""Adapter for a plain folder of images (any camera), with optional depth maps.

Every ``*.png``, ``*.jpg`` and ``*.jpeg`` under the root (recursive, sorted by relative path)
is a frame. A depth map for ``a/b/img.jpg`` is ``<depth_dir>/a/b/img.png``: 16-bit PNG of
metres * ``depth_scale`` (KITTI convention, 256), 0 = no depth, read as far (+inf), so the
maps should be dense. ``depth_dir`` defaults to ``<root>/depth``, whose files are not frames.
Frames without a depth map get the flat-road prior of :mod:`weathergen.depth.ground` with
the horizon at 0.45 H and a camera 1.65 m above the road. The camera has its principal
point at the image centre and the focal length ``focal_px`` (pixels at the image's own size;
default 0.8 x its width, about a 64 degree horizontal field of view).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from weathergen.camera import Camera
from weathergen.datasets.base import DatasetError, Frame
from weathergen.depth.ground import flat_road_depth
from weathergen.imageio import read_depth_png, read_rgb, resize_rgb

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_FOCAL_FRACTION = 0.8
DEFAULT_HORIZON = 0.45


class FolderDataset:
    """All images under ``root`` as one split ``all``, resized to ``size`` = (W, H)."""

    name = "folder"

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "all",
        size: tuple[int, int] = (1024, 512),
        focal_px: float | None = None,
        depth_dir: str | os.PathLike | None = None,
        depth_scale: float = 256.0,
    ):
        if split != "all":
            raise ValueError(
                f"a folder dataset has only the split 'all' (every image under the root), "
                f"got {split!r}"
            )
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(str(self.root), "image folder not found")
        if depth_dir is not None and not Path(depth_dir).is_dir():
            raise DatasetError(str(depth_dir), "depth folder not found")
        self.depth_dir = Path(depth_dir) if depth_dir is not None else self.root / "depth"
        self.split = split
        self.size = (int(size[0]), int(size[1]))
        self.focal_px = focal_px
        self.depth_scale = float(depth_scale)
        root_abs, depth_abs = self.root.resolve(), self.depth_dir.resolve()
        rels = [
            p.relative_to(self.root)
            for p in self.root.rglob("*")
            if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
        ]
        self.files = sorted(
            r.as_posix() for r in rels if not (root_abs / r).is_relative_to(depth_abs)
        )
        if not self.files:
            raise DatasetError(str(self.root), "no .png/.jpg/.jpeg images found")

    def __len__(self) -> int:
        return len(self.files)

    def sources(self) -> list[str]:
        """Image paths relative to the root, one per item."""
        return list(self.files)

    def depth_path(self, index: int) -> Path:
        """Where the depth map of item ``index`` would be."""
        return self.depth_dir / Path(self.files[index]).with_suffix(".png")

    def load(self, index: int) -> Frame:
        """Read and resize item ``index``; depth from its depth map or the flat-road prior."""
        rel = self.files[index]
        image = read_rgb(self.root / rel)
        h0, w0 = image.shape[:2]
        w, h = self.size
        focal = float(self.focal_px) if self.focal_px else DEFAULT_FOCAL_FRACTION * w0
        camera = Camera(
            fx=focal, fy=focal, cx=(w0 - 1) / 2.0, cy=(h0 - 1) / 2.0, width=w0, height=h0
        ).resized(w, h)
        depth_file = self.depth_path(index)
        if depth_file.is_file():
            depth = read_depth_png(depth_file, self.depth_scale)
            depth = cv2.resize(depth, self.size, interpolation=cv2.INTER_NEAREST)
            depth[~(depth > 0)] = np.inf
            source = "file"
        else:
            depth = flat_road_depth(camera, DEFAULT_HORIZON * h, camera.height_m)
            source = "prior"
        return Frame(
            image=resize_rgb(image, self.size),
            depth=depth,
            camera=camera,
            source=rel,
            split=self.split,
            source_size=(w0, h0),
            extra={"depth_source": source},
        )

"""Adapter for a plain folder of images (any camera), with optional depth maps.

Every ``*.png``, ``*.jpg`` and ``*.jpeg`` under the root (recursive, sorted by relative path)
is a frame. A depth map for ``a/b/img.jpg`` is ``<depth_dir>/a/b/img.png``: 16-bit PNG of
metres * ``depth_scale`` (KITTI convention, 256), 0 = no depth, read as far (+inf), so the
maps should be dense. ``depth_dir`` defaults to ``<root>/depth``, whose files are not frames.
Frames without a depth map get the obstacle-aware ground prior of
:mod:`weathergen.depth.stixels` for a camera ``camera_height_m`` above a flat road (default
1.65 m, KITTI's), or with ``depth_model`` (an ONNX file, :mod:`weathergen.depth.learned`,
output of ``depth_model_kind``) that network's depth fitted to the prior's road. ``horizon``
is the horizon row as a fraction of the height, or ``"auto"``: the vanishing point of the
image's lane-like line segments, falling back to the principal point's row (the horizon of a
level camera).

Intrinsics, in pixels at each image's own size: ``fx``, ``fy``, ``cx``, ``cy`` (one focal
length given stands for both), or ``calib``, a file read by
:func:`weathergen.datasets.calib.read_intrinsics` (KITTI ``P_rect_02`` or a 3 x 3 K). Without
them the principal point is the image centre and the focal length 0.8 x the width (a 64
degree horizontal field of view, a typical dash camera; KITTI's is 0.58 x, TuSimple's about
0.78 x). The camera is resized with the image.

As sequences (``weathergen synth --sequences``), each sub-folder is one sequence, its files in
sorted order at ``fps`` frames per second (default 10).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from weathergen.camera import Camera
from weathergen.datasets.base import DatasetError, Frame, SequenceRef
from weathergen.datasets.calib import read_intrinsics
from weathergen.depth.ground import DEFAULT_CAMERA_HEIGHT_M
from weathergen.depth.learned import load_depth_model
from weathergen.depth.monocular import monocular_depth
from weathergen.imageio import read_depth_png, read_rgb, resize_rgb

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
DEFAULT_FOCAL_FRACTION = 0.8
DEFAULT_FPS = 10.0  # frames per second of a folder's sequences (--fps), KITTI raw's rate
INTRINSICS = ("fx", "fy", "cx", "cy")


def check_horizon(horizon: float | str) -> float | None:
    """``"auto"`` -> None, else the horizon as a fraction of the height in (0, 1)."""
    if isinstance(horizon, str) and horizon.strip().lower() == "auto":
        return None
    try:
        fraction = float(horizon)
    except (TypeError, ValueError):
        raise ValueError(
            f"horizon must be 'auto' or a fraction of the height, got {horizon!r}"
        ) from None
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"horizon must be a fraction of the height in (0, 1), got {fraction}")
    return fraction


class FolderDataset:
    """All images under ``root`` as one split ``all``, resized to ``size`` = (W, H)."""

    name = "folder"

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "all",
        size: tuple[int, int] = (1024, 512),
        fx: float | None = None,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        calib: str | os.PathLike | None = None,
        camera_height_m: float = DEFAULT_CAMERA_HEIGHT_M,
        horizon: float | str = "auto",
        depth_dir: str | os.PathLike | None = None,
        depth_scale: float = 256.0,
        depth_model: str | os.PathLike | None = None,
        depth_model_kind: str = "relative",
        depth_model_sha256: str | None = None,
        fps: float = DEFAULT_FPS,
        scan: bool = True,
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
        values = dict(zip(INTRINSICS, (fx, fy, cx, cy), strict=True))
        given = {k: float(v) for k, v in values.items() if v is not None}
        if calib is not None and given:
            raise ValueError(f"give calib or {', '.join(given)}, not both")
        if calib is not None:
            given = dict(zip(INTRINSICS, read_intrinsics(calib), strict=True))
        for key in ("fx", "fy"):
            if key in given and not given[key] > 0:
                raise ValueError(
                    f"{key} must be a positive focal length in pixels, got {given[key]}"
                )
        if not camera_height_m > 0:
            raise ValueError(f"camera height must be positive (metres), got {camera_height_m}")
        self.intrinsics = given
        self.camera_height_m = float(camera_height_m)
        self.horizon = check_horizon(horizon)
        self.depth_scale = float(depth_scale)
        if not fps > 0:
            raise ValueError(f"fps must be positive (frames per second), got {fps}")
        self.fps = float(fps)
        self._sequences: list[SequenceRef] | None = None
        self.depth_model = (
            load_depth_model(depth_model, depth_model_kind, depth_model_sha256)
            if depth_model is not None
            else None
        )
        self.files: list[str] = []
        if not scan:  # frames come from elsewhere (a video): make_frame only
            return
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

    def sequence(self, index: int) -> SequenceRef:
        """Item ``index``'s sequence: the sub-folder holding it (``.`` for the root), its place
        in that sub-folder's sorted files (a numbered run of files is a sequence in order) and
        the folder's ``fps``."""
        if self._sequences is None:
            counts: dict[str, int] = {}
            refs = []
            for rel in self.files:
                folder = Path(rel).parent.as_posix()
                refs.append(SequenceRef(folder, counts.get(folder, 0), self.fps))
                counts[folder] = counts.get(folder, 0) + 1
            self._sequences = refs
        return self._sequences[index]

    def depth_path(self, index: int) -> Path:
        """Where the depth map of item ``index`` would be."""
        return self.depth_dir / Path(self.files[index]).with_suffix(".png")

    def camera(self, width: int, height: int, source: str = "image") -> Camera:
        """The camera of an image of ``width x height`` pixels (before resizing); a principal
        point outside the image raises DatasetError naming ``source``."""
        k = self.intrinsics
        fx = k.get("fx", k.get("fy", DEFAULT_FOCAL_FRACTION * width))
        cx, cy = k.get("cx", (width - 1) / 2.0), k.get("cy", (height - 1) / 2.0)
        if not (0 <= cx < width and 0 <= cy < height):
            raise DatasetError(
                source,
                f"principal point ({cx:g}, {cy:g}) lies outside the {width} x {height} image "
                "(intrinsics are pixels at the image's own size)",
            )
        return Camera(
            fx=fx,
            fy=k.get("fy", fx),
            cx=cx,
            cy=cy,
            width=int(width),
            height=int(height),
            height_m=self.camera_height_m,
        )

    def load(self, index: int) -> Frame:
        """Read and resize item ``index``; depth from its depth map or the ground prior."""
        rel = self.files[index]
        return self.make_frame(read_rgb(self.root / rel), rel, self.depth_path(index))

    def make_frame(self, image: np.ndarray, rel: str, depth_file: Path | None) -> Frame:
        """The :class:`Frame` of an RGB ``image`` named ``rel`` (its source), resized to the
        size, with its camera and its depth: the 16-bit map ``depth_file`` where that is a file,
        else the ground prior (or ``depth_model`` fitted to it). ``load`` reads a file of the
        folder with it; ``weathergen render`` the frames of a video."""
        h0, w0 = image.shape[:2]
        camera = self.camera(w0, h0, str(self.root / rel)).resized(*self.size)
        frame_image = resize_rgb(image, self.size)
        extra: dict = {}
        if depth_file is not None and depth_file.is_file():
            depth = read_depth_png(depth_file, self.depth_scale)
            depth = cv2.resize(depth, self.size, interpolation=cv2.INTER_NEAREST)
            depth[~(depth > 0)] = np.inf
            extra["depth_source"] = "file"
        else:
            given = None if self.horizon is None else self.horizon * camera.height
            depth, record = monocular_depth(
                frame_image, camera, self.camera_height_m, given, model=self.depth_model
            )
            extra.update(record)
        return Frame(
            image=frame_image,
            depth=depth,
            camera=camera,
            source=rel,
            split=self.split,
            source_size=(w0, h0),
            extra=extra,
        )

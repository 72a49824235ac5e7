"""KITTI raw adapter for the depth task (Monodepth2's ``eigen_zhou`` split).

Layout: ``<root>/<date>/calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt`` and
``<root>/<date>/<drive>/image_0{2,3}/data/<frame:010d>.png``,
``.../velodyne_points/data/<frame:010d>.bin``. A split line reads
``2011_09_26/2011_09_26_drive_0022_sync 473 r``: ``l`` = image_02 (camera 2), ``r`` = image_03
(camera 3).

Splits: ``train`` is eigen_zhou's ``train_files.txt`` (39,810 frames) and ``test`` its
``val_files.txt`` (4,424 frames): the paper's 4,424 KITTI test frames are eigen_zhou's
validation list, not Eigen's 697-frame test split. The split folder is, in order: the
``split_dir`` option, the environment variable ``WEATHERGEN_KITTI_SPLITS``, or
``<root>/splits``; it may hold the files directly or in an ``eigen_zhou`` subfolder. Any
other split value is a path to a split file (the frames' split name is then its stem); a
relative path is looked up under the root first, then in the working directory.

Depth (metres, z in the rectified camera of the image): ``depth="lidar"`` projects the
velodyne scan and densifies it (far above the top beam); ``"stereo"`` uses semi-global
matching against the other colour camera; ``"lidar+stereo"`` lets stereo fill what the LiDAR
does not cover, and falls back to stereo alone when a frame has no velodyne scan.
A frame without a velodyne scan in ``"lidar"`` mode (``image_02`` and the per-date
calibration only) gets the obstacle-aware ground prior of :mod:`weathergen.depth.stixels`
with its P_rect intrinsics, the KITTI camera height 1.65 m and the horizon from the image's
vanishing point (else the principal point's row). ``Frame.extra["depth_source"]`` says which
source made the depth (``lidar``, ``stereo``, ``lidar+stereo`` or ``prior``).
``Frame.depth_gt`` is the sparse LiDAR map at the output size (all 0 without a scan).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from weathergen.camera import Camera
from weathergen.datasets.base import (
    DatasetError,
    Frame,
    SequenceRef,
    keep_going,
    resolve_split_path,
)
from weathergen.depth.learned import DepthModel, load_depth_model
from weathergen.depth.lidar import (
    densify,
    extrapolate_up,
    fuse_depth,
    load_velodyne,
    project_to_depth,
    projection_matrix,
    read_calib_file,
)
from weathergen.depth.monocular import monocular_depth
from weathergen.depth.sky import sky_mask
from weathergen.depth.stereo import densify_stereo, stereo_depth
from weathergen.imageio import read_rgb, resize_rgb
from weathergen.paths import leaves_folder

SPLITS_ENV = "WEATHERGEN_KITTI_SPLITS"
SPLIT_FILES = {"train": "train_files.txt", "test": "val_files.txt"}
DEPTH_MODES = ("lidar", "stereo", "lidar+stereo")
MAX_DEPTH_M = 120.0
KITTI_RAW_FPS = 10.0  # the raw recordings' camera rate (Geiger et al. 2013)
CAMERA_HEIGHT_M = 1.65  # the KITTI recording platform's colour cameras above the road


class KittiItem(NamedTuple):
    """One split line: drive folder relative to the root, frame number, camera (2 or 3)."""

    folder: str
    frame: int
    cam: int

    @property
    def date(self) -> str:
        return self.folder.split("/")[0]

    def image(self, cam: int | None = None) -> str:
        """Relative path of this frame's image for camera ``cam`` (default: its own)."""
        return f"{self.folder}/image_0{cam or self.cam}/data/{self.frame:010d}.png"

    def velodyne(self) -> str:
        """Relative path of this frame's velodyne scan."""
        return f"{self.folder}/velodyne_points/data/{self.frame:010d}.bin"


def parse_split_file(path: str | os.PathLike, skipped: list[dict] | None = None) -> list[KittiItem]:
    """Parse a Monodepth2 split file; a malformed line (or a drive folder that leaves the root)
    raises DatasetError (file, line), or is recorded in ``skipped`` (:func:`keep_going`)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(str(path), "split file not found")
    items = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        ok = len(parts) == 3 and "/" in parts[0] and parts[1].isdigit() and parts[2] in ("l", "r")
        if not ok:
            problem = f"line {lineno}: expected '<date>/<drive> <frame> <l|r>', got {line!r}"
            keep_going(DatasetError(str(path), problem), skipped, lineno)
            continue
        if leaves_folder(parts[0].strip("/")):
            problem = f"line {lineno}: drive folder {parts[0]!r} leaves the dataset root"
            keep_going(DatasetError(str(path), problem), skipped, lineno)
            continue
        items.append(KittiItem(parts[0].strip("/"), int(parts[1]), 2 if parts[2] == "l" else 3))
    return items


def resolve_split(root: Path, split: str, split_dir: str | os.PathLike | None) -> Path:
    """The split file for ``split``: 'train', 'test' or a path to a split file (relative: under
    the root first, then the working directory; see :func:`resolve_split_path`)."""
    if split not in SPLIT_FILES:
        return resolve_split_path(split, root)
    base = split_dir or os.environ.get(SPLITS_ENV) or root / "splits"
    base = Path(base)
    name = SPLIT_FILES[split]
    for candidate in (base / name, base / "eigen_zhou" / name):
        if candidate.is_file():
            return candidate
    raise DatasetError(
        str(base / "eigen_zhou" / name),
        f"split file for {split!r} not found; pass split_dir= or set {SPLITS_ENV}",
    )


def projection_camera(p: np.ndarray, width: int, height: int) -> Camera:
    """The pinhole camera (pixels) of a rectified 3 x 4 projection matrix at ``width x height``."""
    return Camera(
        fx=float(p[0, 0]),
        fy=float(p[1, 1]),
        cx=float(p[0, 2]),
        cy=float(p[1, 2]),
        width=int(width),
        height=int(height),
    )


def pair_depth(
    image: np.ndarray,
    pair_path: Path,
    cam: int,
    projections: tuple[np.ndarray, np.ndarray],
    size: tuple[int, int],
) -> np.ndarray:
    """Sparse stereo z-depth (metres, 0 = invalid) at ``size`` of ``image`` from camera ``cam``
    (2 = left, 3 = right colour camera) against the other camera's rectified image at
    ``pair_path``; ``projections`` = the two cameras' 3 x 4 matrices (P2, P3), whose x
    translations give the baseline."""
    pair = read_rgb(pair_path)
    if pair.shape != image.shape:
        raise DatasetError(
            str(pair_path),
            f"size {pair.shape[1]} x {pair.shape[0]} differs from its pair's "
            f"({image.shape[1]} x {image.shape[0]})",
        )
    p2, p3 = projections
    fx = float(p2[0, 0])
    baseline = abs(p2[0, 3] - p3[0, 3]) / fx
    left, right = (image, pair) if cam == 2 else (pair, image)
    reference = "left" if cam == 2 else "right"
    z = stereo_depth(left, right, fx, baseline_m=baseline, reference=reference)
    return cv2.resize(z, size, interpolation=cv2.INTER_NEAREST)


def combine_depth(
    mode: str,
    image: np.ndarray,
    camera: Camera,
    sparse: np.ndarray,
    has_scan: bool,
    stereo: Callable[[], np.ndarray],
    model: DepthModel | None = None,
) -> tuple[np.ndarray, dict]:
    """The dense z-depth (metres, +inf = sky) of depth ``mode`` for the output-size ``image``
    (seen by ``camera``) from the sparse LiDAR map (metres, 0 = none) and ``stereo()`` (sparse
    stereo depth, called only when the mode needs it), and the ``Frame.extra`` entries saying
    where the depth came from.

    The sky comes from the image (:func:`~weathergen.depth.sky.sky_mask`, never where a LiDAR
    return or a valid disparity lies) and is the only far region; everything else gets a
    finite depth (LiDAR completion, stereo, upward extrapolation). ``lidar`` without a scan
    falls back to the obstacle-aware ground prior (camera ``CAMERA_HEIGHT_M`` above the road),
    or with ``model`` to that network's depth fitted to the prior's road
    (:func:`~weathergen.depth.monocular.monocular_depth`).
    """
    z_stereo = stereo() if mode != "lidar" else None
    measured = sparse if z_stereo is None else np.maximum(sparse, z_stereo)
    sky = sky_mask(image, measured)
    if z_stereo is None and not has_scan:
        return monocular_depth(image, camera, CAMERA_HEIGHT_M, sky=sky, model=model)
    if z_stereo is None:
        return densify(sparse, max_depth_m=MAX_DEPTH_M, sky=sky), {"depth_source": mode}
    stereo_dense = densify_stereo(z_stereo, max_depth_m=MAX_DEPTH_M, sky=sky)
    if mode == "lidar+stereo" and has_scan:
        fused = fuse_depth(densify(sparse, max_depth_m=MAX_DEPTH_M), stereo_dense, MAX_DEPTH_M)
        return extrapolate_up(fused, sky), {"depth_source": mode}
    return stereo_dense, {"depth_source": "stereo"}


class KittiDataset:
    """KITTI raw frames of one split, resized to ``size`` = (W, H), with metric depth."""

    name = "kitti"

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        size: tuple[int, int] = (1024, 512),
        depth: str = "lidar",
        split_dir: str | os.PathLike | None = None,
        on_error: str = "raise",
        depth_model: str | os.PathLike | None = None,
        depth_model_kind: str = "relative",
        depth_model_sha256: str | None = None,
    ):
        if depth not in DEPTH_MODES:
            raise ValueError(f"depth must be one of {', '.join(DEPTH_MODES)}, got {depth!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(str(self.root), "KITTI root folder not found")
        self.split_file = resolve_split(self.root, split, split_dir)
        self.split = split if split in SPLIT_FILES else self.split_file.stem
        self.size = (int(size[0]), int(size[1]))
        self.depth = depth
        self.skipped_lines: list[dict] = []  # bad split lines, with on_error="skip"
        skipped = self.skipped_lines if on_error == "skip" else None
        self.items = parse_split_file(self.split_file, skipped)
        self._calib: dict[tuple[str, str], dict[str, np.ndarray]] = {}
        self.depth_model = (
            load_depth_model(depth_model, depth_model_kind, depth_model_sha256)
            if depth_model is not None
            else None
        )

    def __len__(self) -> int:
        return len(self.items)

    def sources(self) -> list[str]:
        """Image paths relative to the root, one per item."""
        return [item.image() for item in self.items]

    def sequence(self, index: int) -> SequenceRef:
        """Item ``index``'s drive, its frame number in the drive and KITTI raw's 10 Hz. Both
        colour cameras of a drive share its weather state (the same drops on both lenses:
        a simplification)."""
        item = self.items[index]
        return SequenceRef(item.folder, item.frame, KITTI_RAW_FPS)

    def _calib_file(self, date: str, name: str) -> dict[str, np.ndarray]:
        key = (date, name)
        if key not in self._calib:
            self._calib[key] = read_calib_file(self.root / date / name)
        return self._calib[key]

    def camera(self, item: KittiItem, width: int, height: int) -> Camera:
        """The P_rect camera of ``item``'s side at the original ``width x height``."""
        p = self._calib_file(item.date, "calib_cam_to_cam.txt")[f"P_rect_0{item.cam}"]
        return projection_camera(p, width, height)

    def lidar_depth(self, item: KittiItem, image_size: tuple[int, int]) -> np.ndarray:
        """Sparse LiDAR z-depth (metres, 0 = none) of ``item`` at the output size."""
        cam_calib = self._calib_file(item.date, "calib_cam_to_cam.txt")
        velo_calib = self._calib_file(item.date, "calib_velo_to_cam.txt")
        points = load_velodyne(self.root / item.velodyne())
        proj = projection_matrix(cam_calib, velo_calib, item.cam)
        return project_to_depth(points, proj, image_size, self.size)

    def stereo_depth(self, item: KittiItem, image: np.ndarray) -> np.ndarray:
        """Sparse stereo z-depth (metres, 0 = invalid) of ``item`` at the output size."""
        other = 3 if item.cam == 2 else 2
        cam_calib = self._calib_file(item.date, "calib_cam_to_cam.txt")
        return pair_depth(
            image,
            self.root / item.image(other),
            item.cam,
            (cam_calib["P_rect_02"], cam_calib["P_rect_03"]),
            self.size,
        )

    def load(self, index: int) -> Frame:
        """Read, resize and compute depth for item ``index``; DatasetError names a bad file."""
        item = self.items[index]
        image = read_rgb(self.root / item.image())
        h0, w0 = image.shape[:2]
        camera = self.camera(item, w0, h0).resized(*self.size)
        has_scan = (self.root / item.velodyne()).is_file()
        frame_image = resize_rgb(image, self.size)
        if has_scan:
            sparse = self.lidar_depth(item, (w0, h0))
        else:
            sparse = np.zeros(self.size[::-1], dtype=np.float32)
        dense, extra = combine_depth(
            self.depth,
            frame_image,
            camera,
            sparse,
            has_scan,
            lambda: self.stereo_depth(item, image),
            self.depth_model,
        )
        return Frame(
            image=frame_image,
            depth=dense,
            camera=camera,
            source=item.image(),
            split=self.split,
            depth_gt=sparse,
            source_size=(w0, h0),
            extra=extra,
        )

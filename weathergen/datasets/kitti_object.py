"""KITTI 3D-object benchmark adapter (detection labels; LiDAR and stereo depth).

Layout as downloaded: ``<root>/training/{image_2,image_3,velodyne,calib,label_2}/NNNNNN.*``
(``.png``, ``.png``, ``.bin``, ``.txt``, ``.txt``) and ``<root>/testing/`` without
``label_2``. ``calib/NNNNNN.txt`` holds, per frame, ``P0``..``P3`` (3 x 4), ``R0_rect``
(3 x 3) and ``Tr_velo_to_cam`` (3 x 4); velodyne points project into image_2 with
P2 . R0_rect . Tr_velo_to_cam (homogeneous; the raw layout's P_rect_02, R_rect_00 and
[R|T]).

Splits, ImageSets style: a split name ``X`` reads ``X.txt`` (one frame id per line, six
digits on disk) from ``<root>/ImageSets/`` or else ``<root>/``; the frames of ``test`` are in
``testing/``, those of every other name in ``training/``. ``training`` and ``testing`` are
every frame of that folder (no split file needed). A value ending in ``.txt`` or containing a
path separator is a split file (relative: under the root first, then the working directory);
its frames are in ``testing/`` when its stem is ``test``. The default splits are ``train`` and
``val`` (the 3,712 / 3,769-frame halves of ``training/`` of Chen et al., 3DOP).

Labels (``training/label_2``): 15 fields per object, ``type truncated occluded alpha x1 y1 x2
y2 h w l x y z rotation_y`` (a 16th, a detector's score, is ignored), into ``Frame.boxes``
(:data:`~weathergen.boxes.BOX_DTYPE`) with the 2D box scaled to the output size and
the 3D box (metres) unchanged; ``DontCare`` regions are kept. Without a ``label_2`` folder
(``testing/``) ``Frame.boxes`` is None. Depth as in :mod:`weathergen.datasets.kitti`
(``depth="lidar"``, ``"stereo"`` or ``"lidar+stereo"``, stereo against image_3);
``Frame.depth_gt`` is the sparse LiDAR map at the output size.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from weathergen.boxes import BOX_DTYPE, TYPE_CHARS, scale_boxes
from weathergen.datasets.base import DatasetError, Frame, resolve_split_path
from weathergen.datasets.kitti import (
    DEPTH_MODES,
    combine_depth,
    pair_depth,
    projection_camera,
)
from weathergen.depth.learned import load_depth_model
from weathergen.depth.lidar import (
    load_velodyne,
    project_to_depth,
    projection_matrix,
    read_calib_file,
)
from weathergen.imageio import read_rgb, resize_rgb

CALIB_KEYS = ("P2", "R0_rect", "Tr_velo_to_cam")
WHOLE_FOLDERS = ("training", "testing")
LABEL_FIELDS = 15


def parse_label_file(path: str | os.PathLike) -> np.ndarray:
    """Objects of a ``label_2`` file as BOX_DTYPE rows (bbox in the labelled image's pixels).

    Raises DatasetError naming the file and the line when the file is missing, a line does not
    have 15 (or 16) fields, a number is not numeric or ``occluded`` is not an integer.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(str(path), "label file not found")
    rows = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        fields = line.split()
        if fields:
            rows.append(_label_row(path, lineno, fields))
    return np.array(rows, dtype=BOX_DTYPE)


def _label_row(path: Path, lineno: int, fields: list[str]) -> tuple:
    def bad(problem: str) -> DatasetError:
        return DatasetError(str(path), f"line {lineno}: {problem}")

    if len(fields) not in (LABEL_FIELDS, LABEL_FIELDS + 1):
        raise bad(
            f"{len(fields)} fields, expected 15: type truncated occluded alpha x1 y1 x2 y2 "
            "h w l x y z rotation_y"
        )
    name = fields[0]
    if not name.isascii() or len(name) > TYPE_CHARS:
        raise bad(f"object type {name!r} is not an ASCII name of at most {TYPE_CHARS} characters")
    try:
        v = [float(x) for x in fields[1:LABEL_FIELDS]]
    except ValueError:
        raise bad(f"non-numeric value in {' '.join(fields[1:LABEL_FIELDS])!r}") from None
    if not v[1].is_integer():
        raise bad(f"occluded must be an integer (0..3, -1 for DontCare), got {fields[2]!r}")
    return (0, name.encode(), v[0], int(v[1]), v[2], v[3:7], v[7:10], v[10:13], v[13])


def parse_id_file(path: Path) -> list[str]:
    """Frame ids (six-digit strings) of an ImageSets split file; DatasetError (file, line)."""
    ids = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        if not text.isdigit():
            raise DatasetError(str(path), f"line {lineno}: expected a frame id, got {line!r}")
        ids.append(f"{int(text):06d}")
    return ids


def _is_path(split: str) -> bool:
    return split.endswith(".txt") or "/" in split or os.sep in split


def resolve_split(root: Path, split: str) -> tuple[str, list[str], str]:
    """(folder, frame ids, split name) of ``split``: an ImageSets name, ``training`` /
    ``testing`` (every frame) or a split file path."""
    if split in WHOLE_FOLDERS:
        images = root / split / "image_2"
        if not images.is_dir():
            raise DatasetError(str(images), "image folder not found")
        return split, sorted(p.stem for p in images.glob("*.png")), split
    if _is_path(split):
        path = resolve_split_path(split, root)
    else:
        places = (root / "ImageSets" / f"{split}.txt", root / f"{split}.txt")
        found = next((p for p in places if p.is_file()), None)
        if found is None:
            raise DatasetError(
                str(places[0]),
                f"split file for {split!r} not found (looked at {places[0]} and {places[1]}); "
                "give --split training for every frame of training/, or a split file path",
            )
        path = found
    folder = "testing" if path.stem == "test" else "training"
    return folder, parse_id_file(path), path.stem


def object_projection(calib: dict[str, np.ndarray]) -> np.ndarray:
    """3 x 4 matrix P2 . R0_rect . Tr_velo_to_cam from a per-frame calibration."""
    tr = calib["Tr_velo_to_cam"]
    cam = {"P_rect_02": calib["P2"], "R_rect_00": calib["R0_rect"]}
    return projection_matrix(cam, {"R": tr[:, :3], "T": tr[:, 3]}, 2)


class KittiObjectDataset:
    """KITTI object-benchmark frames (image_2) of one split, resized to ``size`` = (W, H)."""

    name = "kitti-object"

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        size: tuple[int, int] = (1024, 512),
        depth: str = "lidar",
        depth_model: str | os.PathLike | None = None,
        depth_model_kind: str = "relative",
        depth_model_sha256: str | None = None,
    ):
        if depth not in DEPTH_MODES:
            raise ValueError(f"depth must be one of {', '.join(DEPTH_MODES)}, got {depth!r}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(str(self.root), "KITTI object root folder not found")
        self.folder, self.ids, self.split = resolve_split(self.root, split)
        self.size = (int(size[0]), int(size[1]))
        self.depth = depth
        self.has_labels = (self.root / self.folder / "label_2").is_dir()
        self.depth_model = (
            load_depth_model(depth_model, depth_model_kind, depth_model_sha256)
            if depth_model is not None
            else None
        )

    def __len__(self) -> int:
        return len(self.ids)

    def path(self, kind: str, index: int) -> str:
        """Path relative to the root of item ``index``'s file of ``kind`` (image_2, calib...)."""
        suffix = {"velodyne": ".bin", "calib": ".txt", "label_2": ".txt"}.get(kind, ".png")
        return f"{self.folder}/{kind}/{self.ids[index]}{suffix}"

    def sources(self) -> list[str]:
        """Image paths relative to the root, one per item."""
        return [self.path("image_2", i) for i in range(len(self))]

    def load(self, index: int) -> Frame:
        """Read, resize and compute depth and boxes for item ``index``; DatasetError names a
        bad file."""
        image = read_rgb(self.root / self.path("image_2", index))
        h0, w0 = image.shape[:2]
        needs_p3 = self.depth != "lidar"
        calib = read_calib_file(
            self.root / self.path("calib", index), CALIB_KEYS + (("P3",) if needs_p3 else ())
        )
        p2 = calib["P2"]
        camera = projection_camera(p2, w0, h0).resized(*self.size)
        scan = self.root / self.path("velodyne", index)
        has_scan = scan.is_file()
        if has_scan:
            sparse = project_to_depth(
                load_velodyne(scan), object_projection(calib), (w0, h0), self.size
            )
        else:
            sparse = np.zeros(self.size[::-1], dtype=np.float32)
        pair = self.root / self.path("image_3", index)
        resized = resize_rgb(image, self.size)
        dense, extra = combine_depth(
            self.depth,
            resized,
            camera,
            sparse,
            has_scan,
            lambda: pair_depth(image, pair, 2, (p2, calib["P3"]), self.size),
            self.depth_model,
        )
        boxes = None
        if self.has_labels:
            labels = parse_label_file(self.root / self.path("label_2", index))
            boxes = scale_boxes(labels, self.size[0] / w0, self.size[1] / h0)
        return Frame(
            image=resized,
            depth=dense,
            camera=camera,
            source=self.path("image_2", index),
            split=self.split,
            depth_gt=sparse,
            boxes=boxes,
            source_size=(w0, h0),
            extra=extra,
        )

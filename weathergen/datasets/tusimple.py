"""TuSimple lane-detection adapter (1280 x 720 frames, lanes as x per labelled row).

Label files are JSON lines ``{"lanes": [[x, ...], ...], "h_samples": [y, ...],
"raw_file": "clips/..."}`` with x = -2 where a lane has no point at that row; ``raw_file``
is relative to the dataset root. Splits: ``train`` reads label_data_0313.json,
label_data_0531.json and label_data_0601.json (2858 + 358 + 410 frames; each may also be
the ``*_with_classes.json`` variant, in the root or in ``labels/``; the parts present are
used), ``test`` reads test_label.json (2,782 frames; test_tasks_0627.json lists the raw files
without lanes). Any other split value is the path of a label file (split name: its stem),
looked up under the root first, then in the working directory. Labels must lie inside the
image they label: labels of the 1280 x 720 originals used with resized copies are an error.

There is no calibration and no depth: the depth is the obstacle-aware ground prior of
:mod:`weathergen.depth.stixels` (vehicles take the depth of their ground contact) with the
horizon at the lanes' vanishing point (without usable lanes: the vanishing point of the
image's line segments, else 0.4 H) and the camera height estimated from the lane spacing;
the focal length defaults to 1000 px at 1280 x 720.
Lanes and rows are returned at the output size, padded to fixed shapes (6 lanes x 56 rows)
with -2 so that frames stack.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from weathergen.camera import Camera
from weathergen.datasets.base import (
    DatasetError,
    Frame,
    SequenceRef,
    keep_going,
    resolve_split_path,
)
from weathergen.depth.ground import (
    TUSIMPLE_FOCAL_PX,
    TUSIMPLE_SIZE,
    estimate_camera_height,
    horizon_from_image,
    vanishing_point,
)
from weathergen.depth.learned import load_depth_model
from weathergen.depth.monocular import monocular_depth
from weathergen.imageio import read_rgb, resize_rgb
from weathergen.paths import leaves_folder

TRAIN_PARTS = ("label_data_0313", "label_data_0531", "label_data_0601")
TEST_LABELS = "test_label.json"
MAX_LANES = 6
TUSIMPLE_FPS = 20.0  # a clip is 20 frames over one second (1.jpg ... 20.jpg)
MAX_ROWS = 56
MISSING = -2
HORIZON_BAND = (0.2, 0.55)
DEFAULT_HORIZON = 0.4


@dataclass(frozen=True)
class LaneLabel:
    """One label line: image path relative to the root, lanes (n x rows) and rows, in pixels."""

    raw_file: str
    lanes: np.ndarray
    h_samples: np.ndarray
    label_file: str
    line: int


def parse_label_file(path: str | os.PathLike, skipped: list[dict] | None = None) -> list[LaneLabel]:
    """Parse a TuSimple JSON-lines label file; a bad line raises DatasetError (file, line), or
    is recorded in ``skipped`` (:func:`~weathergen.datasets.base.keep_going`)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(str(path), "label file not found")
    labels = []
    with path.open(errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                labels.append(_parse_line(path, lineno, line))
            except DatasetError as e:
                keep_going(e, skipped, lineno)
    return labels


def _parse_line(path: Path, lineno: int, line: str) -> LaneLabel:
    def bad(problem: str) -> DatasetError:
        return DatasetError(str(path), f"line {lineno}: {problem}")

    try:
        record = json.loads(line)
    except json.JSONDecodeError as err:
        raise bad(f"not valid JSON ({err.msg})") from None
    if not isinstance(record, dict):
        raise bad("expected a JSON object")
    missing = [k for k in ("lanes", "h_samples", "raw_file") if k not in record]
    if missing:
        raise bad(f"missing key(s) {', '.join(missing)}")
    raw_file, lanes, rows = record["raw_file"], record["lanes"], record["h_samples"]
    if not isinstance(raw_file, str) or not raw_file:
        raise bad("raw_file must be a non-empty string")
    if leaves_folder(raw_file):
        raise bad(f"raw_file {raw_file!r} leaves the dataset root")
    if not isinstance(lanes, list) or not isinstance(rows, list):
        raise bad("lanes and h_samples must be lists")
    try:
        rows_arr = np.asarray(rows, dtype=np.float64)
        lanes_arr = np.asarray(lanes, dtype=np.float64).reshape(len(lanes), rows_arr.size)
    except (TypeError, ValueError):
        raise bad(f"each lane needs {len(rows)} numbers, one per h_samples row") from None
    if rows_arr.ndim != 1:
        raise bad("h_samples must be a list of numbers")
    if rows_arr.size > MAX_ROWS or len(lanes) > MAX_LANES:
        raise bad(f"{len(lanes)} lanes x {rows_arr.size} rows exceeds {MAX_LANES} x {MAX_ROWS}")
    return LaneLabel(raw_file, lanes_arr, rows_arr, str(path), lineno)


def _train_files(root: Path) -> list[Path]:
    found = []
    for part in TRAIN_PARTS:
        for folder in (root, root / "labels"):
            hit = next(
                (
                    folder / f"{part}{suffix}.json"
                    for suffix in ("", "_with_classes")
                    if (folder / f"{part}{suffix}.json").is_file()
                ),
                None,
            )
            if hit is not None:
                found.append(hit)
                break
    if not found:
        names = ", ".join(f"{p}.json" for p in TRAIN_PARTS)
        raise DatasetError(str(root), f"no TuSimple train labels found (looked for {names})")
    return found


def _test_file(root: Path) -> Path:
    for folder in (root, root / "labels"):
        if (folder / TEST_LABELS).is_file():
            return folder / TEST_LABELS
    raise DatasetError(
        str(root / TEST_LABELS),
        "test labels not found (test_tasks_0627.json lists the raw files only, without lanes)",
    )


def scale_lanes(
    lanes: np.ndarray, h_samples: np.ndarray, size: tuple[int, int], source: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Lanes and rows of a ``source`` (W, H) image scaled to ``size`` (W, H): x * W / w and
    y * H / h rounded to int32 and kept inside the frame (the last column / row at most),
    padded to 6 x 56 / 56 with -2."""
    (w, h), (w0, h0) = size, source
    out_lanes = np.full((MAX_LANES, MAX_ROWS), MISSING, dtype=np.int32)
    out_rows = np.full(MAX_ROWS, MISSING, dtype=np.int32)
    n, r = lanes.shape[0], h_samples.size
    x = np.minimum(np.rint(lanes * (w / w0)), w - 1)
    y = np.minimum(np.rint(h_samples * (h / h0)), h - 1)
    out_lanes[:n, :r] = np.where(lanes >= 0, x, MISSING)
    out_rows[:r] = np.where(h_samples >= 0, y, MISSING)
    return out_lanes, out_rows


def check_inside(label: LaneLabel, width: int, height: int) -> None:
    """Raise DatasetError (label file, line) when a lane point or row of ``label`` lies outside
    its ``width`` x ``height`` image (pixels): labels made for a larger copy of the image."""
    xs = label.lanes[label.lanes >= 0]
    ys = label.h_samples[label.h_samples >= 0]
    if (xs.size and xs.max() >= width) or (ys.size and ys.max() >= height):
        x_max = float(xs.max()) if xs.size else 0.0
        y_max = float(ys.max()) if ys.size else 0.0
        raise DatasetError(
            label.label_file,
            f"line {label.line}: lane points reach x = {x_max:g}, y = {y_max:g}, outside the "
            f"{width} x {height} image {label.raw_file} (labels of a larger copy of the image?)",
        )


def horizon_row(lanes: np.ndarray, h_samples: np.ndarray, image: np.ndarray) -> tuple[float, str]:
    """Horizon row (pixels) of ``image`` and where it came from: the lanes' vanishing point
    clamped to 0.2-0.55 H (``"lanes"``); without one, the image's
    (:func:`~weathergen.depth.ground.horizon_from_image`, ``"image"``), else 0.4 H
    (``"default"``)."""
    height = image.shape[0]
    vp = vanishing_point(lanes, h_samples)
    if vp is None:
        row, found = horizon_from_image(image, DEFAULT_HORIZON * height)
        return row, "image" if found else "default"
    return float(np.clip(vp[1], HORIZON_BAND[0] * height, HORIZON_BAND[1] * height)), "lanes"


class TusimpleDataset:
    """TuSimple labelled frames of one split, resized to ``size`` = (W, H)."""

    name = "tusimple"

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        size: tuple[int, int] = (1024, 512),
        focal_px: float = TUSIMPLE_FOCAL_PX,
        on_error: str = "raise",
        depth_model: str | os.PathLike | None = None,
        depth_model_kind: str = "relative",
        depth_model_sha256: str | None = None,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(str(self.root), "TuSimple root folder not found")
        if split == "train":
            files = _train_files(self.root)
        elif split == "test":
            files = [_test_file(self.root)]
        else:
            files = [resolve_split_path(split, self.root)]
        self.label_files = files
        self.split = split if split in ("train", "test") else Path(split).stem
        self.size = (int(size[0]), int(size[1]))
        self.focal_px = float(focal_px)
        self.skipped_lines: list[dict] = []  # bad label lines, with on_error="skip"
        skipped = self.skipped_lines if on_error == "skip" else None
        self.labels = [label for f in files for label in parse_label_file(f, skipped)]
        self.depth_model = (
            load_depth_model(depth_model, depth_model_kind, depth_model_sha256)
            if depth_model is not None
            else None
        )

    def __len__(self) -> int:
        return len(self.labels)

    def sources(self) -> list[str]:
        """Image paths relative to the root, one per item."""
        return [label.raw_file for label in self.labels]

    def sequence(self, index: int) -> SequenceRef:
        """Item ``index``'s clip (``clips/<date>/<clip>``), its frame number in the clip (the
        labelled ``20.jpg`` is frame 19: files 1-20.jpg) and the clips' 20 frames per second."""
        path = PurePosixPath(self.labels[index].raw_file)
        try:
            frame = int(path.stem) - 1
        except ValueError:
            frame = 0
        return SequenceRef(path.parent.as_posix(), max(frame, 0), TUSIMPLE_FPS)

    def load(self, index: int) -> Frame:
        """Read and resize item ``index`` with its lanes and flat-road depth at the output size."""
        label = self.labels[index]
        image = read_rgb(self.root / label.raw_file)
        h0, w0 = image.shape[:2]
        check_inside(label, w0, h0)
        w, h = self.size
        horizon0, horizon_source = horizon_row(label.lanes, label.h_samples, image)
        height_m = estimate_camera_height(label.lanes, label.h_samples, horizon0)
        focal = self.focal_px * w0 / TUSIMPLE_SIZE[0]
        camera = Camera(
            fx=focal,
            fy=focal,
            cx=(w0 - 1) / 2.0,
            cy=(h0 - 1) / 2.0,
            width=w0,
            height=h0,
            height_m=height_m,
        ).resized(w, h)
        horizon = (horizon0 + 0.5) * h / h0 - 0.5
        lanes, rows = scale_lanes(label.lanes, label.h_samples, self.size, (w0, h0))
        frame_image = resize_rgb(image, self.size)
        depth, record = monocular_depth(
            frame_image, camera, height_m, horizon, model=self.depth_model
        )
        record["horizon_source"] = horizon_source
        return Frame(
            image=frame_image,
            depth=depth,
            camera=camera,
            source=label.raw_file,
            split=self.split,
            lanes=lanes,
            h_samples=rows,
            source_size=(w0, h0),
            extra=record,
        )

"""What every dataset adapter yields: one frame at the output size, with its depth and labels."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from weathergen.camera import Camera
from weathergen.errors import DatasetError

log = logging.getLogger(__name__)


def keep_going(error: DatasetError, skipped: list[dict] | None, line: int) -> None:
    """Raise ``error`` (a bad line of a split or label file), or with ``skipped`` (a run with
    ``--on-error skip``) record it there as ``{"file", "line", "error"}`` and go on."""
    if skipped is None:
        raise error
    skipped.append({"file": error.path, "line": line, "error": error.problem})


@dataclass
class Frame:
    """One clean frame resized to the output size.

    image: uint8 RGB, H x W x 3. depth: float32 z-depth in metres, H x W, dense, +inf where far
    (sky). depth_gt: float32 sparse ground-truth depth (KITTI LiDAR), 0 = no point, or None.
    lanes: int32 n_lanes x n_rows x-coordinates at output scale, -2 = no point (TuSimple), or None;
    h_samples: int32 rows of those points at output scale. boxes: object labels, one
    :data:`~weathergen.boxes.BOX_DTYPE` row per object (2D box in output pixels,
    3D box in metres), or None where the dataset has no box labels. source: path of the clean
    image relative to the dataset root (or a demo id). split: the split this frame belongs to.
    source_size: (W, H) of the image as read, before resizing (None: rendered at the size).
    """

    image: np.ndarray
    depth: np.ndarray
    camera: Camera
    source: str
    split: str
    depth_gt: np.ndarray | None = None
    lanes: np.ndarray | None = None
    h_samples: np.ndarray | None = None
    boxes: np.ndarray | None = None
    source_size: tuple[int, int] | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SequenceRef:
    """Where a frame sits in time: sequence ``id`` (a KITTI drive, a TuSimple clip, a folder's
    sub-folder, a demo drive), its frame number ``frame`` counted from the sequence's first
    frame (0) and the sequence's frame rate ``fps``, so the frame's time is frame / fps s."""

    id: str
    frame: int
    fps: float

    @property
    def time_s(self) -> float:
        return self.frame / self.fps


class NoSequences(DatasetError):
    """A dataset whose frames belong to no sequence (kitti-object: single images)."""


def sequence_of(dataset, index: int) -> SequenceRef:
    """The :class:`SequenceRef` of item ``index`` (the adapter's ``sequence(index)``);
    :class:`NoSequences` for an adapter without sequences."""
    method = getattr(dataset, "sequence", None)
    if method is None:
        raise NoSequences(
            f"--dataset {dataset.name}",
            "its frames are single images that belong to no sequence (no drive, clip or "
            "sub-folder), so --sequences does not apply; synthesise it without --sequences",
        )
    return method(index)


class Dataset(Protocol):
    """A dataset adapter: an indexable list of frame references for one split.

    ``load(i)`` does the I/O and depth estimation for item i and returns a :class:`Frame` at
    ``size``; it raises :class:`DatasetError` naming the offending file. ``sources`` lists an
    identifier per item (used in error reports and the manifest).
    """

    name: str
    split: str
    size: tuple[int, int]

    def __len__(self) -> int: ...

    def sources(self) -> Sequence[str]: ...

    def load(self, index: int) -> Frame: ...


def iterate(dataset: Dataset) -> Iterator[Frame]:
    """Yield every frame of ``dataset`` in order."""
    for i in range(len(dataset)):
        yield dataset.load(i)


def resolve_split_path(split: str | os.PathLike, root: str | os.PathLike) -> Path:
    """The file a ``--split`` path names: absolute as given; relative, under ``root`` first,
    then under the working directory (a split or label file usually lives in the dataset).

    For a relative path, logs (INFO, logger ``weathergen.datasets.base``) which file was used
    and why; raises DatasetError listing every place looked at when none is a file.
    """
    given = Path(split)
    if given.is_absolute():
        if not given.is_file():
            raise DatasetError(str(given), "split file not found")
        return given
    places = [
        (Path(root) / given, "relative to --root"),
        (Path.cwd() / given, "relative to the working directory"),
    ]
    found = [(path, how) for path, how in places if path.is_file()]
    if not found:
        looked = " and ".join(str(path) for path, _ in places)
        raise DatasetError(str(split), f"split file not found (looked at {looked})")
    path, how = found[0]
    note = ""
    if len(found) > 1 and not found[1][0].samefile(path):
        note = f"; {found[1][0]} also exists and was not used"
    log.info("--split %s: using %s (%s%s)", split, path, how, note)
    return path

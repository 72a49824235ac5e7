"""What every dataset adapter yields: one frame at the output size, with its depth and labels."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from weathergen.camera import Camera


class DatasetError(RuntimeError):
    """A problem with one input file; the message names the file and the problem."""

    def __init__(self, path: str, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


@dataclass
class Frame:
    """One clean frame resized to the output size.

    image: uint8 RGB, H x W x 3. depth: float32 z-depth in metres, H x W, dense, +inf where far
    (sky). depth_gt: float32 sparse ground-truth depth (KITTI LiDAR), 0 = no point, or None.
    lanes: int32 n_lanes x n_rows x-coordinates at output scale, -2 = no point (TuSimple), or None;
    h_samples: int32 rows of those points at output scale. source: path of the clean image
    relative to the dataset root (or a demo id). split: the split this frame belongs to.
    """

    image: np.ndarray
    depth: np.ndarray
    camera: Camera
    source: str
    split: str
    depth_gt: np.ndarray | None = None
    lanes: np.ndarray | None = None
    h_samples: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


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

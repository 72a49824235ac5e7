"""The memory plan of inference on real frames (``enhance apply``): will a frame fit, and if not,
which tile size does.

A frame's peak is modelled as ``workspace + per_column x W + per_px x W x H`` bytes: the
workspace (weights, kernels' scratch), what grows with the width alone (a row-streamed runner's
line buffers, ``enhance.inference.stream``) and what grows with the area (a whole-frame runner's
feature
maps; the frame's own float copies for every runner).  :func:`probe` measures it once, as the
rise of the peak (``enhance.engine.memplan.measure_peak``: the resident set's high-water mark on
the CPU, ``torch.cuda.max_memory_allocated`` on CUDA) of three small frames through the same
runner and :func:`enhance.inference.frame.enhance_image` (two widths, two heights), and the frame's
own
copies around tiled windows by one frame through an identity runner.  :func:`plan_frame` checks
a frame against the budget (``--memory-budget``, else what the process holds plus 90 % of the
memory available, as training plans) and, when it does not fit whole (or in the ``--tile`` asked
for), picks the largest tile that does; a frame whose own copies alone exceed the budget is a
:class:`FrameDoesNotFit` naming the need and the budget, raised before anything is allocated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from enhance.engine.memplan import GIB, MARGIN, measure_peak, memory_budget
from enhance.inference.frame import DEFAULT_OVERLAP, MULTIPLE, Runner, enhance_image, quantize
from enhance.inference.stream import AUTO_MIN_WIDTH
from enhance.padding import round_up

# (width, height) of the probe frames.  Row-streamed: the narrowest width streamed
# (enhance.inference.stream.AUTO_MIN_WIDTH) and twice it, tall enough to fill every line buffer
# (ours33 at
# 768 px: 90.7 MB peak at 32 rows, 105.6 at 128, 107.2 at 512); whole frames: two areas
STREAMED_PROBES = ((768, 128), (1536, 128))
WHOLE_PROBES = ((256, 128), (512, 256))
IDENTITY_PROBE = (1024, 512)  # the frame the copies around tiled windows are measured on
# frames up to this many pixels run without a plan unless a --memory-budget is given: every
# network here fits one whole on a machine with a few GiB (ours71 whole at 1024 x 512, the
# heaviest, peaks at ~2 GiB), and the probe costs about a third of such a frame's time
PLAN_FROM_PX = 2**20
TILE_SIDES = (2048, 1536, 1024, 768, 512, 384, 256, 128)  # px: the tiles tried, largest first


class FrameDoesNotFit(MemoryError):
    """A frame needs more memory than the budget even in the smallest tile."""


@dataclass(frozen=True)
class FramePeak:
    """Peak rise of one frame through a runner, bytes: ``workspace + per_column x W +
    per_px x W x H`` whole; tiled, the window's share plus ``frame_per_px x W x H`` (the
    frame's input, padded and output copies on the host, which tiling does not shrink)."""

    workspace: float
    per_column: float
    per_px: float
    frame_per_px: float
    min_tile: int = 0  # px: smaller tiles would not stream (the model above is then not theirs)

    def whole(self, width: int, height: int) -> float:
        return MARGIN * (self.workspace + self.per_column * width + self.per_px * width * height)

    def tiled(self, width: int, height: int, tile: int, overlap: int) -> float:
        side = round_up(tile, MULTIPLE) + 2 * round_up(overlap, MULTIPLE)
        tw, th = min(width, side), min(height, side)
        return self.whole(tw, th) + MARGIN * self.frame_per_px * width * height


@dataclass(frozen=True)
class FramePlan:
    """How one frame runs: ``tile`` px (0 = whole), the estimate and budget in bytes."""

    width: int
    height: int
    tile: int
    estimate: float
    budget: float
    source: str
    asked_tile: int

    def line(self, name: str) -> str:
        """The one line apply prints when the plan differs from what was asked."""
        asked = f"tiles of {self.asked_tile} px" if self.asked_tile else "whole"
        return (
            f"memory plan: {name} ({self.width}x{self.height}) does not fit {asked} in the "
            f"budget of {self.budget / GIB:.1f} GiB ({self.source}): tiles of {self.tile} px, "
            f"~{self.estimate / GIB:.1f} GiB"
        )


def _bgr(runner: Runner, image: np.ndarray, tile: int, overlap: int) -> None:
    """``image`` through ``runner`` to the 8-bit BGR array that ``weathergen.imageio.write_png``
    encodes: what ``enhance apply`` allocates for a frame."""
    import cv2

    cv2.cvtColor(quantize(enhance_image(runner, image, tile, overlap)), cv2.COLOR_RGB2BGR)


def probe(runner: Runner, device: torch.device) -> FramePeak:
    """Measure :class:`FramePeak` for ``runner``: two probe frames (:data:`STREAMED_PROBES` for a
    row-streamed runner, whose peak grows with the width, :data:`WHOLE_PROBES` otherwise, whose
    peak grows with the area) and one through an identity runner for the frame's own copies.
    Costs about 0.6 of a 1024 x 512 frame's time (streamed) or 0.3 (whole)."""

    def frame(wh: tuple[int, int]) -> np.ndarray:
        return np.full((wh[1], wh[0], 3), 0.5, np.float32)

    frame_per_px = 0.0
    if device.type == "cpu":  # on CUDA the frame's copies live in host memory, not the budget's
        big = frame(IDENTITY_PROBE)
        copies = measure_peak(lambda: _bgr(torch.clone, big, 256, DEFAULT_OVERLAP), device)
        frame_per_px = copies / big.shape[0] / big.shape[1]
    streamed = bool(getattr(runner, "streamed", False))
    small, large = STREAMED_PROBES if streamed else WHOLE_PROBES
    _bgr(runner, frame((small[0], 32)), 0, 0)  # warm-up: one-time allocations

    def peak_of(wh: tuple[int, int]) -> float:
        return measure_peak(lambda: _bgr(runner, frame(wh), 0, 0), device)

    p1, p2 = peak_of(small), peak_of(large)
    (w1, h1), (w2, h2) = small, large
    if streamed:  # the line buffers grow with the width; the area holds the frame's copies
        per_px = frame_per_px
        per_column = max(p2 - p1 - per_px * (w2 * h2 - w1 * h1), 0.0) / (w2 - w1)
    else:
        per_column = 0.0
        per_px = max(max(p2 - p1, 0.0) / (w2 * h2 - w1 * h1), frame_per_px)
    workspace = max(p1 - per_column * w1 - per_px * w1 * h1, 0.0)
    min_tile = AUTO_MIN_WIDTH if streamed else 0
    return FramePeak(workspace, per_column, per_px, frame_per_px, min_tile)


def plan_frame(
    peak: FramePeak,
    width: int,
    height: int,
    budget: tuple[float, str],
    tile: int = 0,
    overlap: int = DEFAULT_OVERLAP,
) -> FramePlan:
    """The plan for a ``width`` x ``height`` frame: ``tile`` as asked where it fits, else the
    largest of :data:`TILE_SIDES` below it that does (for a row-streamed runner none below
    :data:`~enhance.inference.stream.AUTO_MIN_WIDTH`, which would run whole and hold more than the
    strips
    do); :class:`FrameDoesNotFit` if none does."""
    limit, source = budget

    def need(t: int) -> float:
        return peak.tiled(width, height, t, overlap) if t else peak.whole(width, height)

    candidates = [tile] + [
        t for t in TILE_SIDES if (tile == 0 or t < tile) and peak.min_tile <= t < max(width, height)
    ]
    for t in candidates:
        if need(t) <= limit:
            return FramePlan(width, height, t, need(t), limit, source, tile)
    asked = f"in tiles of {tile} px" if tile else "whole"
    smallest = candidates[-1]
    tiled = (
        f", ~{need(smallest) / GIB:.1f} GiB in tiles of {smallest} px" if smallest != tile else ""
    )
    alone = MARGIN * peak.frame_per_px * width * height
    raise FrameDoesNotFit(
        f"{width}x{height} needs ~{need(tile) / GIB:.1f} GiB {asked}{tiled} (the frame's own "
        f"copies ~{alone / GIB:.1f} GiB), over the budget of {limit / GIB:.1f} GiB ({source}); "
        "free memory, raise --memory-budget, or resize the frame"
    )


class Planner:
    """Per-frame plans for one apply run: probes the runner once, at the first frame that needs a
    plan (above :data:`PLAN_FROM_PX`, or any frame with an explicit ``budget_gb``), and keeps
    one plan per frame size."""

    def __init__(self, runner: Runner, budget_gb: float | None = None):
        self.runner = runner
        self.device = torch.device(getattr(runner, "device", "cpu"))
        self.budget_gb = budget_gb
        self.peak: FramePeak | None = None
        self.plans: dict[tuple[int, int, int, int], FramePlan] = {}

    def plan(self, width: int, height: int, tile: int, overlap: int) -> FramePlan | None:
        """The frame's plan, or None where it runs as asked without one."""
        if self.budget_gb is None and width * height <= PLAN_FROM_PX:
            return None
        key = (width, height, tile, overlap)
        if key not in self.plans:
            if self.peak is None:
                self.peak = probe(self.runner, self.device)
            budget = memory_budget(self.device, self.budget_gb)
            self.plans[key] = plan_frame(self.peak, width, height, budget, tile, overlap)
        return self.plans[key]

"""``enhance apply``: run a trained enhancer on real camera frames (image folder, image, video).

Inputs (``INPUT``):

* a folder: every image in it (``IMAGE_EXTS``, case-insensitive; names starting with '.' are
  left out), sorted by relative path, sub-folders with ``recursive``; an output folder inside the
  input folder is never scanned.  Output: ``OUT/<relative path>.png`` (the suffix replaced by
  .png; when two inputs would map to one name, e.g. a.jpg and a.png, both keep their suffix:
  a.jpg.png, a.png.png).
* one image: ``OUT/<stem>.png``.
* one video (``VIDEO_EXTS``, read with ``cv2.VideoCapture``): numbered PNG frames
  ``OUT/<stem>/000000.png``, ...; with ``video_out`` one lossless FFV1 video ``OUT/<stem>.mkv``
  at the source frame rate (30 fps when the container gives none) instead; OpenCV's writer
  keeps even frame sizes only (an odd last row / column is dropped, with a warning).

Every output has its input's size (padding and tiling: ``enhance.inference.frame``) and is a
lossless PNG,
8-bit RGB (``bit_depth=16``: 16-bit).  Images are decoded with EXIF orientation applied; gray
inputs are replicated to RGB, an alpha channel is dropped, 16-bit inputs are scaled by 1/65535,
float TIFFs clipped to [0, 1].  The network output is clamped to [0, 1] and rounded.

Memory: a frame over a megapixel (every frame with ``memory_budget``) is checked against the
budget before it runs (``enhance.inference.plan``); one that does not fit whole, or in the ``tile``
asked for, runs in the largest tiles that do (one line says so), and one that fits in no tile
stops with an error naming the need and the budget, so a huge frame never ends in an OOM kill.

Files are written to a hidden temporary name in the output folder and renamed into place, so an
interrupted run never leaves a partial output (atomic against a kill, not fsync'd against power
loss).  An existing output is kept (and counted as "existing") unless ``overwrite``, so rerunning
an interrupted command resumes it; an existing ``--video-out`` video is kept whole.

An unreadable input raises :class:`FrameError` (naming the file); with ``on_error='skip'`` it is
reported, listed in ``OUT/skipped.json`` (``[{"file", "reason"}]``, written in skip mode even when
empty) and the run goes on.  A video that stops decoding early is indistinguishable from its end
for OpenCV: a warning is printed when fewer frames decode than the container announced.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from enhance.inference.frame import (
    DEFAULT_OVERLAP,
    Progress,
    Runner,
    enhance_image,
    quantize,
    within_frame,
)
from enhance.inference.plan import FrameDoesNotFit, FramePlan, Planner
from runkit.atomicio import atomic_write_text
from weathergen.imageio import write_png

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv")
VIDEO_FOURCC = "FFV1"  # lossless, in Matroska
VIDEO_SUFFIX = ".mkv"
DEFAULT_FPS = 30.0
SKIPPED_JSON = "skipped.json"
PNG_LEVEL = 3  # zlib compression level of the output PNGs
# frames of at least this many megapixels show their own progress (tiles or rows done, time
# left) on the progress bar, where the frame counter alone would sit still for minutes: streamed
# on one CPU thread ours33 takes 10.1 s at 1024 x 512 (benchmarks/bench_infer.md), so about
# 15 min for an 8000 x 6000 frame (ours71 about 50 min)
FRAME_PROGRESS_MEGAPIXELS = 4.0


class FrameError(ValueError):
    """An input that cannot be read: ``file`` and ``reason``."""

    def __init__(self, file: str | os.PathLike, reason: str):
        super().__init__(f"{file}: {reason}")
        self.file = str(file)
        self.reason = reason


@dataclass
class ApplyOptions:
    """How ``apply`` runs; sizes in pixels."""

    tile: int = 0
    overlap: int = DEFAULT_OVERLAP
    bit_depth: int = 8
    overwrite: bool = False
    on_error: str = "error"  # error | skip
    recursive: bool = False
    video_out: bool = False
    progress: bool = True
    memory_budget: float | None = None  # GiB; None = what is available (enhance.inference.plan)


@dataclass
class Stats:
    written: int = 0
    existing: int = 0
    skipped: list[dict] = field(default_factory=list)


# -- reading and writing ---------------------------------------------------------------------


def to_float_rgb(img: np.ndarray) -> np.ndarray:
    """A decoded OpenCV image (gray, BGR or BGRA; uint8, uint16 or float) -> float32 H x W x 3
    RGB in [0, 1]."""
    import cv2

    if img.dtype == np.uint8:
        f = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        f = img.astype(np.float32) / 65535.0
    elif img.dtype in (np.float32, np.float64):
        f = np.nan_to_num(img.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0).clip(0, 1)
    else:
        raise ValueError(f"unsupported pixel type {img.dtype}")
    if f.ndim == 2:
        f = f[:, :, None]
    if f.ndim != 3 or f.shape[2] not in (1, 3, 4) or 0 in f.shape:
        raise ValueError(f"unsupported image shape {img.shape}")
    if f.shape[2] == 1:
        return np.ascontiguousarray(np.repeat(f, 3, axis=2))
    return cv2.cvtColor(f[:, :, :3], cv2.COLOR_BGR2RGB)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """float32 H x W x 3 RGB in [0, 1] from an image file; FrameError when it cannot be read."""
    import cv2

    try:
        data = np.fromfile(path, dtype=np.uint8)  # also non-ASCII paths
    except OSError as e:
        raise FrameError(path, f"cannot read ({e.strerror or e})") from e
    img = cv2.imdecode(data, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR) if data.size else None
    if img is None:
        raise FrameError(path, "unreadable or corrupt image")
    try:
        return to_float_rgb(img)
    except ValueError as e:
        raise FrameError(path, str(e)) from e


def _tmp_name(path: Path, suffix: str = "") -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}{suffix}")


def write_frame(path: Path, rgb: np.ndarray) -> None:
    """Write an output frame (RGB uint8 / uint16) as a lossless PNG atomically
    (``weathergen.imageio.write_png``, zlib level :data:`PNG_LEVEL`), making its folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, rgb, level=PNG_LEVEL)


def write_json(path: Path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


# -- what to read ------------------------------------------------------------------------------


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder)
        return True
    except ValueError:
        return False


def list_images(folder: Path, out: Path, recursive: bool = False) -> list[tuple[Path, Path]]:
    """(input, output) pairs of a folder's images, sorted by relative path (see the module
    docstring for the naming)."""
    out_r = out.resolve()
    if folder.resolve() == out_r:
        raise ValueError(f"--out {out} is the input folder: choose another output folder")
    found = folder.rglob("*") if recursive else folder.iterdir()
    rels = sorted(
        p.relative_to(folder)
        for p in found
        if p.is_file()
        and p.suffix.lower() in IMAGE_EXTS
        and not any(part.startswith(".") for part in p.relative_to(folder).parts)
        and not _inside(p, out_r)
    )
    names: dict[Path, list[Path]] = {}
    for r in rels:
        names.setdefault(r.with_suffix(".png"), []).append(r)
    pairs = []
    for r in rels:
        target = r.with_suffix(".png")
        if len(names[target]) > 1:
            target = r.with_name(r.name + ".png")
        pairs.append((folder / r, out / target))
    return pairs


def _check_not_input(src: Path, dst: Path) -> None:
    if dst.exists() and dst.resolve() == src.resolve():
        raise ValueError(f"{src}: the output would overwrite the input; choose another --out")


# -- the loop --------------------------------------------------------------------------------


def _video_frames(cap) -> Iterator[np.ndarray]:
    while True:
        ok, frame = cap.read()
        if not ok:
            return
        yield frame


def _inputs(source: Path, out: Path, recursive: bool) -> tuple[list[tuple[Path, Path]], bool]:
    """((input image, output PNG) pairs, whether ``source`` is a video) for ``apply``; a video
    has no pairs (its frames are numbered as they decode).  FileNotFoundError / ValueError for
    a missing source, an empty folder or a file that is neither image nor video."""
    if not source.exists():
        raise FileNotFoundError(f"{source}: no such file or folder")
    if source.is_dir():
        images = list_images(source, out, recursive)
        if not images:
            raise ValueError(
                f"{source}: no images ({', '.join(IMAGE_EXTS)})"
                + ("" if recursive else "; --recursive looks into sub-folders")
            )
        return images, False
    if source.suffix.lower() in VIDEO_EXTS:
        return [], True
    if source.suffix.lower() in IMAGE_EXTS:
        return [(source, out / source.with_suffix(".png").name)], False
    raise ValueError(
        f"{source}: not an image ({', '.join(IMAGE_EXTS)}) or video ({', '.join(VIDEO_EXTS)})"
    )


class _Enhancer:
    """``enhancer(image, name)``: one frame (float32 H x W x 3 RGB) through ``runner`` as
    ``apply`` runs it, quantized to ``opts.bit_depth`` RGB: in the memory plan's tile (its line
    noted once per plan), with its progress on ``bar`` when it is large, and an out-of-memory
    RuntimeError raised as MemoryError with a --tile hint.  ``note`` writes above the bar."""

    def __init__(self, runner: Runner, opts: ApplyOptions, bar, note: Callable[[str], None]):
        self.runner, self.opts, self.bar, self.note = runner, opts, bar, note
        self.planner = Planner(runner, opts.memory_budget)
        self.announced: set[FramePlan] = set()
        self.noted: set[tuple[int, int]] = set()  # frame sizes told they show no progress

    def __call__(self, image: np.ndarray, name: str | os.PathLike) -> np.ndarray:
        tile = self.tile_for(image, name)
        progress = self.progress(image, name, tile)
        try:
            y = enhance_image(self.runner, image, tile, self.opts.overlap, progress=progress)
        except RuntimeError as e:  # torch's CUDA / CPU allocation failures
            text = str(e).lower()
            if "out of memory" not in text and "can't allocate memory" not in text:
                raise
            h, w = image.shape[:2]
            streamed = getattr(self.runner, "streamed", False)
            hint = (
                "a smaller --tile"
                if tile
                else ("--tile 512" if streamed else "--tile 512 or --stream-rows 16")
            )
            raise MemoryError(f"{name}: out of memory at {w}x{h}; try {hint}") from e
        return quantize(y, self.opts.bit_depth)

    def tile_for(self, image: np.ndarray, name: str | os.PathLike) -> int:
        """The tile the frame runs in: the one asked for, or the memory plan's."""
        h, w = image.shape[:2]
        try:
            plan = self.planner.plan(w, h, self.opts.tile, self.opts.overlap)
        except FrameDoesNotFit as e:
            raise FrameDoesNotFit(f"{name}: {e}") from None
        if plan is None or plan.tile == self.opts.tile:
            return self.opts.tile
        if plan not in self.announced:
            self.announced.add(plan)
            self.note(plan.line(str(name)))
        return plan.tile

    def progress(self, image: np.ndarray, name: str | os.PathLike, tile: int) -> Progress | None:
        """For a frame of FRAME_PROGRESS_MEGAPIXELS or more: a callback showing its progress
        on the bar, or (once per size) a note that it runs in one pass with no progress."""
        h, w = image.shape[:2]
        if not self.opts.progress or h * w < FRAME_PROGRESS_MEGAPIXELS * 1e6:
            return None
        unit = within_frame(self.runner, h, w, tile)
        if not unit:
            if (w, h) not in self.noted:
                self.noted.add((w, h))
                self.note(
                    f"note: {name}: {w}x{h} ({h * w / 1e6:.1f} MP) runs as one pass with no "
                    "progress within the frame; --tile 1024 reports each tile"
                )
            return None
        start = time.perf_counter()

        def show(done: int, total: int) -> None:
            spent = time.perf_counter() - start
            left = f", ~{spent * (total - done) / done:.0f} s left" if done else ""
            self.bar.set_postfix_str(f"frame {100 * done // total}% ({unit} {done}/{total}{left})")

        return show


def apply(
    runner: Runner,
    source: str | os.PathLike,
    out: str | os.PathLike,
    opts: ApplyOptions | None = None,
    warn: Callable[[str], None] = print,
) -> dict:
    """Enhance ``source`` (folder, image or video) into the folder ``out``; return a summary
    dict: written, existing, skipped (list of {file, reason}), seconds, fps (frames written per
    second, wall clock of the loop), out.  Raises FrameError (unless ``on_error='skip'``),
    ValueError for bad arguments, OSError for output failures, MemoryError (with a --tile hint)
    when a frame does not fit."""
    opts = opts or ApplyOptions()
    if opts.on_error not in ("error", "skip"):
        raise ValueError(f"on_error must be 'error' or 'skip', got {opts.on_error!r}")
    if opts.video_out and opts.bit_depth != 8:
        raise ValueError("--video-out writes 8-bit video: drop --bit-depth 16")
    source, out = Path(source), Path(out)
    images, is_video = _inputs(source, out, opts.recursive)
    out.mkdir(parents=True, exist_ok=True)
    for src, dst in images:
        _check_not_input(src, dst)

    from tqdm import tqdm

    stats = Stats()
    cap = None
    total = len(images)
    if is_video:
        import cv2

        cap = cv2.VideoCapture(str(source))
        announced = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
        total = max(announced, 0) or None
    bar = tqdm(total=total, unit="frame", desc="apply", disable=not opts.progress, leave=False)

    def note(message: str) -> None:
        with tqdm.external_write_mode():  # keep the progress bar intact
            warn(message)

    def fail(err: FrameError) -> None:
        if opts.on_error == "error":
            raise err
        note(f"warning: skipped {err.file}: {err.reason}")
        stats.skipped.append({"file": err.file, "reason": err.reason})

    enhance = _Enhancer(runner, opts, bar, note)
    t0 = time.perf_counter()
    try:
        for src, dst in images:
            if dst.exists() and not opts.overwrite:
                stats.existing += 1
            else:
                try:
                    image = read_image(src)
                except FrameError as e:
                    fail(e)
                else:
                    write_frame(dst, enhance(image, src))
                    stats.written += 1
            bar.update(1)  # after the frame: the bar says frames done, not frames begun
        if is_video:
            _apply_video(cap, source, out, opts, stats, enhance, bar, fail, note)
    finally:
        bar.close()
        if cap is not None:
            cap.release()
        if opts.on_error == "skip":
            write_json(out / SKIPPED_JSON, stats.skipped)
    seconds = time.perf_counter() - t0
    return {
        "out": str(out),
        "written": stats.written,
        "existing": stats.existing,
        "skipped": stats.skipped,
        "seconds": seconds,
        "fps": stats.written / seconds if seconds > 0 else 0.0,
    }


def _apply_video(cap, source: Path, out: Path, opts, stats: Stats, enhance, bar, fail, warn):
    import cv2

    if not cap.isOpened():
        fail(FrameError(source, "cannot open video (corrupt or unsupported codec)"))
        return
    announced = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    fps = cap.get(cv2.CAP_PROP_FPS)
    if not fps or not math.isfinite(fps) or fps <= 0:
        fps = DEFAULT_FPS
    n = 0
    if opts.video_out:
        dst = out / (source.stem + VIDEO_SUFFIX)
        _check_not_input(source, dst)
        if dst.exists() and not opts.overwrite:
            warn(f"note: kept existing {dst} (--overwrite redoes it)")
            stats.existing += 1
            return
        tmp = _tmp_name(dst, VIDEO_SUFFIX)  # VideoWriter picks the container by the suffix
        writer = None
        try:
            for frame in _video_frames(cap):
                y = enhance(to_float_rgb(frame), f"{source} frame {n}")
                if writer is None:
                    size = (y.shape[1], y.shape[0])
                    if size[0] % 2 or size[1] % 2:
                        warn(
                            f"warning: {source}: {size[0]}x{size[1]} is odd; OpenCV's video "
                            "writer keeps even sizes (the last row / column is dropped): PNG "
                            "frames (no --video-out) keep the exact size"
                        )
                    fourcc = cv2.VideoWriter_fourcc(*VIDEO_FOURCC)
                    writer = cv2.VideoWriter(str(tmp), fourcc, fps, size)
                    if not writer.isOpened():
                        raise OSError(f"{dst}: cv2.VideoWriter cannot write {VIDEO_FOURCC}")
                elif (y.shape[1], y.shape[0]) != size:
                    raise FrameError(source, f"frame {n} changes size to {y.shape[1]}x{y.shape[0]}")
                writer.write(cv2.cvtColor(y, cv2.COLOR_RGB2BGR))
                n += 1
                bar.update(1)
            if writer is not None:
                writer.release()
                writer = None
                if n:
                    os.replace(tmp, dst)
        except FrameError as e:
            fail(e)
            return
        finally:
            if writer is not None:
                writer.release()
            tmp.unlink(missing_ok=True)
        stats.written += n
    else:
        folder = out / source.stem
        while True:
            dst = folder / f"{n:06d}.png"
            if dst.exists() and not opts.overwrite:
                if not cap.grab():  # advance without decoding
                    break
                stats.existing += 1
            else:
                ok, frame = cap.read()
                if not ok:
                    break
                write_frame(dst, enhance(to_float_rgb(frame), f"{source} frame {n}"))
                stats.written += 1
            n += 1
            bar.update(1)
    if n == 0:
        fail(FrameError(source, "no frame could be decoded (corrupt or unsupported video)"))
    elif 0 < n < announced:
        warn(f"warning: {source}: decoding stopped after {n} of {announced} announced frames")


def format_summary(summary: dict) -> str:
    """One line: frames written, existing kept, skipped, seconds, frames/s."""
    line = (
        f"wrote {summary['written']} frames to {summary['out']} in {summary['seconds']:.1f} s "
        f"({summary['fps']:.2f} frames/s)"
    )
    if summary["existing"]:
        line += f"; kept {summary['existing']} existing outputs (--overwrite redoes them)"
    if summary["skipped"]:
        line += f"; skipped {len(summary['skipped'])} unreadable (listed in {SKIPPED_JSON})"
    return line

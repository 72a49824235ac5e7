"""frame -> depth -> parameters -> effects -> shard rows, over shards, with workers and resume.

A run is split into shard tasks (consecutive frames of one split). Every frame's seed depends only
on the run seed, the split and the frame's index, and every shard is written by one worker under
a temporary name and renamed when complete, so the output is byte-identical whatever the number
of workers, the order they finish in, or how often the run was interrupted and restarted. A rerun
keeps a finished shard only while it is intact (the manifest's SHA-256, else its chunk checksums)
and holds the output folder's lock (:mod:`runkit.runlock`) for the whole run.

Three ways to execute the tasks, same bytes from each: in this process (``workers=1``), a local
multiprocessing pool (``workers=N``), or a Dask cluster (``scheduler="tcp://HOST:PORT"`` or
``"local"``, see :mod:`weathergen.distributed`). A run can also be cut into ``num_shards``
independent parts (array jobs): part ``I`` takes the planned shards ``k`` with
``k % num_shards == I`` (round-robin over the plan, so every part gets a mix of splits) and
writes a part manifest instead of ``manifest.json``; ``weathergen merge`` joins the parts.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from runkit.atomicio import sha256_file
from runkit.runlock import FolderLock, ParentWatch
from weathergen import __version__
from weathergen.datasets import DatasetError, build, default_splits
from weathergen.datasets.base import sequence_of
from weathergen.effects.compose import FrameRenderer
from weathergen.effects.util import keep_freed_memory
from weathergen.imageio import read_rgb
from weathergen.sampling import SamplingConfig, frame_seed, sample_variants, to_row
from weathergen.sequences import SequenceConfig
from weathergen.shards import (
    MANIFEST,
    REDO,
    ShardError,
    ShardInfo,
    ShardWriter,
    check_chunks,
    identity_problems,
    part_manifest_name,
    resume_facts,
    shard_info,
    write_manifest,
    write_part_manifest,
)

if TYPE_CHECKING:
    from multiprocessing.sharedctypes import Synchronized

log = logging.getLogger(__name__)


class SynthesisError(RuntimeError):
    """A run that produced nothing: no frame planned, or every frame skipped."""


MIN_FRAME_PX = 16  # the least frame side --size takes
KEEP_ASPECT_MULTIPLE = 8  # px: the height of --size WIDTHx0 is a multiple of this (networks)
# px: a resize within this of the input's aspect (what rounding a side to a multiple of 8 can
# give) is not called a stretch
ASPECT_TOLERANCE_PX = KEEP_ASPECT_MULTIPLE / 2
# Peak memory of rendering one frame, per output pixel: the rise of peak RSS of a demo frame's
# synthesis (4 variants) from 1024 x 512 to 2048 x 1024 was 227 bytes a pixel; with margin.
FRAME_BYTES_PER_PX = 240
MEMORY_SHARE = 0.9  # of the memory available now, what the frames in flight may take
GIB = 1024**3


class InsufficientMemory(SynthesisError, MemoryError):
    """The frames of ``--size`` would not fit in the memory available (checked before any)."""


def memory_available() -> tuple[float, str]:
    """(bytes this machine can give a run now, where that came from): psutil's available
    memory, or the cgroup's limit less its usage where that is less."""
    import psutil  # type: ignore[import-untyped]

    free = float(psutil.virtual_memory().available)
    source = "available memory"
    for limit, usage in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        try:
            text = Path(limit).read_text().strip()
            if text != "max" and int(text) < 2**60:
                left = float(int(text) - int(Path(usage).read_text()))
                if left < free:
                    free, source = left, "cgroup limit"
            break
        except (OSError, ValueError):
            continue
    return free, source


def check_memory(size: tuple[int, int], frames_in_flight: int = 1) -> float:
    """The estimated peak (bytes) of rendering ``frames_in_flight`` frames of ``size`` at once
    (:data:`FRAME_BYTES_PER_PX`); :class:`InsufficientMemory` naming the size, the estimate and
    the memory available when it exceeds :data:`MEMORY_SHARE` of it. Checked before a frame is
    loaded, so a huge ``--size`` stops at once instead of inside an allocation."""
    w, h = size
    need = float(w) * float(h) * FRAME_BYTES_PER_PX * max(1, frames_in_flight)
    free, source = memory_available()
    if need > MEMORY_SHARE * free:
        per = f" ({frames_in_flight} workers at once)" if frames_in_flight > 1 else ""
        raise InsufficientMemory(
            f"--size {w}x{h}: rendering needs about {need / GIB:.1f} GiB{per} "
            f"({FRAME_BYTES_PER_PX} bytes a pixel), but only {free / GIB:.1f} GiB of memory is "
            f"available ({source}); choose a smaller --size"
            + (" or fewer --workers" if frames_in_flight > 1 else "")
        )
    return need


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines a run's output (stored in every shard and the manifest).

    ``size``: (W, H) pixels of the frames; H = 0 keeps the aspect of the run's first input
    frame (:func:`resolve_size`; the shards and the manifest record the height it gave).
    ``sequences``: sequence-coherent weather (:mod:`weathergen.sequences`), None = every frame
    drawn on its own (and then absent from :meth:`to_json`, as before it existed)."""

    dataset: str
    root: str | None = None
    splits: tuple[str, ...] = ()
    size: tuple[int, int] = (1024, 512)
    seed: int = 0
    shard_size: int = 64
    limit: int | None = None
    compression: str = "zstd"
    on_error: str = "raise"
    refine_haze: bool = True
    dataset_options: dict = field(default_factory=dict)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    sequences: SequenceConfig | None = None

    def resolved_splits(self) -> tuple[str, ...]:
        return self.splits if self.splits else default_splits(self.dataset)

    def to_json(self) -> str:
        d = asdict(self)
        d["root"] = str(Path(self.root).resolve()) if self.root else None
        d["splits"] = list(self.resolved_splits())
        if d["sequences"] is None:
            del d["sequences"]
        if d["sampling"]["lens"] == "variant":  # as runs before the setting stored it
            del d["sampling"]["lens"]
        return json.dumps(d, sort_keys=True)


@dataclass(frozen=True)
class ShardTask:
    """Frames [start, stop) of one split. ``split`` is the split's name (a split file's stem),
    ``source`` what the dataset adapter was opened with (a name or a split-file path)."""

    split: str
    index: int
    start: int
    stop: int
    source: str = ""

    @property
    def name(self) -> str:
        return f"{self.split}-{self.index:05d}.h5"


# Opened dataset adapters, most recently used last. Bounded: a long-lived process (a Dask
# worker, a notebook) that synthesises many configurations would otherwise keep every adapter
# (and whatever split lists or calibration it holds) for ever.
_DATASETS: OrderedDict = OrderedDict()
_DATASETS_MAX = 4


def _dataset(cfg: SynthConfig, split: str):
    key = (cfg.to_json(), split)
    ds = _DATASETS.pop(key, None)
    if ds is None:
        ds = build(cfg.dataset, cfg.root, split, cfg.size, cfg.on_error, **cfg.dataset_options)
    _DATASETS[key] = ds
    while len(_DATASETS) > _DATASETS_MAX:
        _DATASETS.popitem(last=False)
    return ds


def plan(cfg: SynthConfig) -> list[ShardTask]:
    """The shard tasks of a run (parses split lists; touches no image)."""
    tasks = []
    names: dict[str, str] = {}
    for split in cfg.resolved_splits():
        ds = _dataset(cfg, split)
        if ds.split in names:
            raise ValueError(
                f"splits {names[ds.split]!r} and {split!r} share the name {ds.split!r}"
            )
        names[ds.split] = split
        n = len(ds) if cfg.limit is None else min(len(ds), cfg.limit)
        if cfg.sequences is not None and n:
            sequence_of(ds, 0)  # NoSequences for a dataset of single images, before any work
        for k, start in enumerate(range(0, n, cfg.shard_size)):
            tasks.append(ShardTask(ds.split, k, start, min(n, start + cfg.shard_size), split))
    return tasks


def skipped_lines(cfg: SynthConfig) -> list[dict]:
    """The split / label lines the datasets of ``cfg`` skipped (``on_error="skip"``), as
    manifest ``skipped`` rows: split, file, line, error."""
    rows = []
    for split in cfg.resolved_splits():
        ds = _dataset(cfg, split)
        rows += [{"split": ds.split, **row} for row in getattr(ds, "skipped_lines", [])]
    return rows


def select(tasks: list[ShardTask], num_shards: int = 1, shard_index: int = 0) -> list[ShardTask]:
    """The tasks of part ``shard_index`` of ``num_shards``: planned shard ``k`` (its position in
    :func:`plan`) belongs to part ``k % num_shards`` (round-robin)."""
    if num_shards < 1:
        raise ValueError(f"--num-shards must be at least 1, got {num_shards}")
    if not 0 <= shard_index < num_shards:
        raise ValueError(
            f"--shard-index must be in 0..{num_shards - 1} for --num-shards {num_shards}, "
            f"got {shard_index}"
        )
    return [t for k, t in enumerate(tasks) if k % num_shards == shard_index]


def render_frame(frame, cfg: SynthConfig, seed: int) -> tuple[list[np.ndarray], np.ndarray]:
    """All degraded variants of one frame and their parameter rows."""
    if cfg.sequences is not None:
        raise ValueError("a run with sequences renders with render_sequence_frame")
    variants = sample_variants(cfg.sampling, seed, frame.camera)
    keep_freed_memory()  # this synth process's frame-sized temporaries reuse memory
    renderer = FrameRenderer(frame.image, frame.depth, frame.camera, cfg.refine_haze)
    images, rows = [], []
    for vp in variants:
        img, stats = renderer.render(vp)
        images.append(img)
        rows.append(to_row(vp, 0, stats["n_streaks"]))
    return images, np.stack(rows)


def render_sequence_frame(
    frame, cfg: SynthConfig, ref
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, int]:
    """All degraded variants of frame ``ref.frame`` of sequence ``ref``
    (:class:`~weathergen.datasets.base.SequenceRef`) under ``cfg.sequences``: the images, their
    parameter rows, their sequence rows and the sequence seed."""
    from weathergen.sequences import sequence_weather

    assert cfg.sequences is not None
    weather = sequence_weather(cfg.sampling, cfg.sequences, cfg.seed, ref, frame.camera)
    keep_freed_memory()
    renderer = FrameRenderer(frame.image, frame.depth, frame.camera, cfg.refine_haze)
    images, rows, seq_rows = [], [], []
    for fw in weather.frame(ref.frame):
        img, stats = renderer.render(fw.params, fw.drops)
        images.append(img)
        rows.append(to_row(fw.params, 0, stats["n_streaks"]))
        seq_rows.append(fw.row)
    return images, np.stack(rows), np.stack(seq_rows), weather.seed


def keep_aspect_height(width: int, source: tuple[int, int]) -> int:
    """The height (px) that keeps the aspect of a ``source`` = (W, H) px image at ``width`` px,
    rounded to the nearest multiple of :data:`KEEP_ASPECT_MULTIPLE`, at least
    :data:`MIN_FRAME_PX` (the least frame side ``--size`` takes)."""
    exact = width * source[1] / source[0]
    m = KEEP_ASPECT_MULTIPLE
    return max(-(-MIN_FRAME_PX // m) * m, int(round(exact / m)) * m)


def _input_size(ds, index: int) -> tuple[int, int] | None:
    """(W, H) px of item ``index``'s image as stored: read from its file where the adapter
    names one under its root, else from the loaded frame (None: rendered at any size)."""
    root = getattr(ds, "root", None)
    if root is not None:
        path = Path(root) / ds.sources()[index]
        if path.is_file():
            h, w = read_rgb(path).shape[:2]
            return w, h
    return ds.load(index).source_size


def resolve_size(cfg: SynthConfig) -> SynthConfig:
    """``cfg`` with a fixed ``size``: a height of 0 (``--size WIDTHx0``) becomes the height that
    keeps the aspect of the first frame of the first split (:func:`keep_aspect_height`; with
    ``on_error="skip"`` the first readable one). The same inputs give the same size, so a
    resumed run matches its first part. ValueError for a dataset that renders its frames (demo)."""
    width, height = cfg.size
    if height != 0:
        return cfg
    split = cfg.resolved_splits()[0]
    probe = build(cfg.dataset, cfg.root, split, (width, width), cfg.on_error, **cfg.dataset_options)
    for i in range(len(probe)):
        try:
            source = _input_size(probe, i)
        except DatasetError:
            if cfg.on_error != "skip":
                raise
            continue
        if source is None:
            raise ValueError(
                f"--size {width}x0 keeps the aspect of the input images, but {cfg.dataset} frames "
                f"are rendered at any size: give the height (e.g. --size {width}x{width // 2})"
            )
        size = (width, keep_aspect_height(width, source))
        log.info(
            "--size %dx0: %d x %d keeps the aspect of the first frame, %s (%d x %d; height "
            "rounded to a multiple of %d)",
            width,
            *size,
            probe.sources()[i],
            *source,
            KEEP_ASPECT_MULTIPLE,
        )
        return replace(cfg, size=size)
    raise SynthesisError(
        f"--size {width}x0: no readable frame in split {split!r} to take the aspect from"
    )


def resize_note(
    source: tuple[int, int], size: tuple[int, int], split: str = "", kept_from: str = ""
) -> str | None:
    """What resizing a ``source`` = (W, H) px frame (of ``split``) to ``size`` does, in words:
    a stretch (the aspect changes by more than :data:`ASPECT_TOLERANCE_PX`) with its factor and
    the way to keep the aspect, and an upsampling; None when it only shrinks the frame evenly.
    ``kept_from``: the size came from ``--size WIDTHx0`` and this first frame (then a stretch
    says that these frames have another aspect than it)."""
    (w0, h0), (w, h) = source, size
    sx, sy = w / w0, h / h0
    parts = []
    stretched = min(abs(h - w * h0 / w0), abs(w - h * w0 / h0)) > ASPECT_TOLERANCE_PX
    if stretched:
        factor, axis = (sy / sx, "vertically") if sy > sx else (sx / sy, "horizontally")
        parts.append(
            f"frames are stretched {factor:.2f}x {axis} (aspect {w0 / h0:.2f} -> {w / h:.2f})"
        )
    if sx > 1 or sy > 1:
        if not stretched:
            parts.append(f"frames are upsampled {max(sx, sy):.2f}x")
        elif sx > 1 and sy > 1:
            parts.append(f"upsampled {sx:.2f}x horizontally, {sy:.2f}x vertically")
        else:
            parts.append(
                f"upsampled {max(sx, sy):.2f}x {'vertically' if sy > 1 else 'horizontally'}"
            )
    if not parts:
        return None
    note = " and ".join(parts)
    if stretched and kept_from:
        note += f"; --size {w}x0 gave {kept_from} from the first frame's aspect, not theirs"
    elif stretched:
        note += (
            f"; --size {w}x0 keeps the aspect ({w} x {keep_aspect_height(w, source)}, the height "
            f"rounded to a multiple of {KEEP_ASPECT_MULTIPLE})"
        )
    where = f" ({split})" if split else ""
    return f"input {w0} x {h0}{where} -> --size {w} x {h}: {note}"


def synth_shard(
    task: ShardTask,
    cfg: SynthConfig,
    out_dir: Path,
    progress=None,
    guard: Callable[[Path], None] | None = None,
) -> dict:
    """Render and write one shard; returns its manifest entry, skipped frames and the distinct
    input sizes (W, H) of its frames (``input_sizes``, in the order first seen).

    ``guard(path)``: called before each frame and before the finished shard is renamed into
    place; it raises (:class:`~runkit.runlock.RunGone`) when the run this worker writes for
    is over, and the shard's temporary file is dropped (:mod:`runkit.runlock`)."""
    ds = _dataset(cfg, task.source or task.split)
    attrs = {
        "split": task.split,
        "dataset": cfg.dataset,
        "size": np.array(cfg.size, np.int64),
        "config": cfg.to_json(),
        "version": __version__,
        "shard_index": task.index,
        "frame_range": np.array([task.start, task.stop], np.int64),
    }
    writer = None
    skipped = []
    sizes: list[tuple[int, int]] = []  # distinct (W, H) of the images as read
    try:
        for i in range(task.start, task.stop):
            if guard is not None:
                guard(out_dir / task.name)
            try:
                frame = ds.load(i)
            except DatasetError as e:
                if cfg.on_error != "skip":
                    raise
                skipped.append(
                    {"split": task.split, "index": i, "file": e.path, "error": e.problem}
                )
                if progress is not None:
                    progress(1)
                continue
            if frame.source_size is not None and tuple(frame.source_size) not in sizes:
                sizes.append((int(frame.source_size[0]), int(frame.source_size[1])))
            sequence = None
            if cfg.sequences is None:
                seed = frame_seed(cfg.seed, task.split, i)
                images, rows = render_frame(frame, cfg, seed)
            else:
                ref = sequence_of(ds, i)
                images, rows, seq_rows, seed = render_sequence_frame(frame, cfg, ref)
                sequence = (ref.id, seq_rows)
            if writer is None:
                attrs["camera"] = frame.camera.to_json()
                writer = ShardWriter(
                    out_dir / task.name,
                    cfg.size,
                    attrs,
                    lanes_shape=None if frame.lanes is None else frame.lanes.shape,
                    with_depth_gt=frame.depth_gt is not None,
                    compression=cfg.compression,
                    with_boxes=frame.boxes is not None,
                    with_sequences=cfg.sequences is not None,
                )
            writer.add(frame, i, seed, images, rows, sequence)
            if progress is not None:
                progress(1)
        if writer is not None:
            writer.close(skipped, guard=guard)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is None:
        return {"task": task, "info": None, "skipped": skipped, "input_sizes": sizes}
    info, _ = shard_info(out_dir / task.name)
    return {"task": task, "info": info, "skipped": skipped, "input_sizes": sizes}


def _smaller(source: tuple[int, int], size: tuple[int, int]) -> bool:
    return source[0] < size[0] or source[1] < size[1]


def _recorded_digests(out: Path, names: list[str], cfg: SynthConfig) -> dict[str, str]:
    """file -> SHA-256 of the shards that the manifests ``names`` in ``out`` list for ``cfg``."""
    digests: dict[str, str] = {}
    for name in names:
        try:
            doc = json.loads((out / name).read_text())
            if doc["config"] == json.loads(cfg.to_json()):
                digests.update({e["file"]: e["sha256"] for e in doc["shards"]})
        except (OSError, ValueError, KeyError, TypeError):
            continue  # no manifest (an interrupted first run) or a damaged one
    return digests


def _existing(
    path: Path, cfg: SynthConfig, digest: str | None, task: ShardTask | None = None
) -> tuple[ShardInfo, list[dict]] | None:
    """A finished, intact shard from an earlier run of the same configuration, or None.

    Intact: its SHA-256 is ``digest`` (what the earlier run's manifest recorded), its metadata
    parses, its content digest holds (:func:`~weathergen.shards.check_digest`) and so does its
    whole-file checksum (format 1.3), and, when no manifest lists it, every chunk passes its
    checksum. A damaged shard, one of an older format (no content digest or whole-file
    checksum: before 1.3) and one that is not the shard ``task`` plans under that name (a file
    renamed or copied there) is deleted, with a warning, so the run writes it again. An intact
    shard of another configuration is an error: the folder holds another run's output.
    """
    if not path.is_file():
        return None
    damage: list[str] = []
    if digest is not None and sha256_file(path) != digest:
        damage = [f"{path}: its SHA-256 differs from the manifest's"]
    stored = ident = None
    if not damage:
        try:
            stored, ident, lacks = resume_facts(path)
            damage = [] if lacks is None else [lacks]
        except ShardError as e:
            damage = [str(e)]
    if not damage and digest is None:
        damage = check_chunks(path)
    if not damage and stored != cfg.to_json():
        raise ShardError(
            f"{path}: written with a different configuration; use another --out folder or "
            "delete the old shards"
        )
    if not damage and task is not None and ident is not None:
        planned = {
            "split": task.split,
            "shard_index": task.index,
            "frame_range": [task.start, task.stop],
        }
        damage = identity_problems(path, ident, planned)
    if damage:
        first = (
            damage[0].removeprefix(f"{path}: ").replace(f"; {REDO}", "").replace(f": {REDO}", "")
        )
        warnings.warn(f"{path}: {first}; synthesising it again", RuntimeWarning, stacklevel=2)
        path.unlink()
        return None
    return shard_info(path, sha256=digest)  # the file's, checked above (None: computed there)


_COUNTER: Synchronized[int] | None = None  # the pool's frame counter, in each worker
_WATCH: ParentWatch | None = None  # the worker's tie to the run's process


def _init_worker(counter, watch: ParentWatch | None = None) -> None:
    global _COUNTER, _WATCH
    _COUNTER = counter
    _WATCH = watch
    if watch is not None:
        watch.start()  # the worker ends the moment the run's process dies
    import cv2

    from weathergen.depth.learned import set_threads

    cv2.setNumThreads(1)
    set_threads(1)  # a --depth-model's onnxruntime session, opened in the worker


def _count(n: int) -> None:
    assert _COUNTER is not None, "_count runs in pool workers, after _init_worker"
    with _COUNTER.get_lock():
        _COUNTER.value += n


def _run_task(args) -> dict:
    task, cfg, out_dir = args
    return synth_shard(task, cfg, out_dir, progress=_count, guard=_WATCH)


def _remove_temps(out: Path, names: list[str]) -> int:
    """Delete the temporary files (``.NAME.tmp-PID``) that writers of ``names`` left behind.

    Only this run's names: array-job parts sharing a folder must not delete each other's files
    in progress.
    """
    wanted = set(names)
    n = 0
    for path in out.iterdir():  # one listing, not one per shard (network file systems)
        name = path.name
        cut = name.rfind(".tmp-")
        if name.startswith(".") and cut > 0 and name[1:cut] in wanted:
            path.unlink(missing_ok=True)
            n += 1
    return n


def _execute(todo, cfg, out, workers, scheduler, retries, bar, on_result, lock: FolderLock):
    """Run ``todo`` with the chosen backend, calling ``on_result`` for each finished task.

    Workers write for this run only while it holds ``lock``: a Dask task checks the lock
    (:class:`~runkit.runlock.LockGuard`); a pool worker holds the lock files open and
    watches a pipe to this process (:class:`~runkit.runlock.ParentWatch`), so it exits the
    moment this process dies, however it dies, and renames nothing into ``out`` after that."""
    if not todo:
        return
    if scheduler is not None:
        from weathergen.distributed import run_tasks

        def done(r):
            bar.update(r["task"].stop - r["task"].start)
            on_result(r)

        run_tasks(
            synth_shard,
            todo,
            cfg,
            out,
            scheduler,
            workers=workers,
            retries=retries,
            on_result=done,
            guard=lock.guard(),
        )
        return
    if workers <= 1 or len(todo) <= 1:
        for t in todo:
            on_result(synth_shard(t, cfg, out, progress=bar.update))
        return
    ctx = mp.get_context("spawn")  # spawned: a worker inherits only the descriptors given it
    counter = ctx.Value("q", 0)
    alive_r, alive_w = os.pipe()  # the write end stays here: end of file = this process died
    watch = ParentWatch(alive_r, lock.fds())
    try:
        with ctx.Pool(workers, initializer=_init_worker, initargs=(counter, watch)) as pool:
            pending = pool.imap_unordered(_run_task, [(t, cfg, out) for t in todo])
            seen = 0
            it = iter(pending)
            while True:
                try:
                    on_result(it.next(timeout=0.25))
                except mp.TimeoutError:
                    pass
                except StopIteration:
                    break
                with counter.get_lock():
                    now = counter.value
                bar.update(now - seen)
                seen = now
    finally:
        os.close(alive_w)
        os.close(alive_r)


Outcome = dict[str, tuple[ShardInfo | None, list[dict]]]  # shard file -> (info, skipped frames)


def _sort_existing(
    mine: list[ShardTask], out: Path, cfg: SynthConfig, digests: dict[str, str]
) -> tuple[Outcome, list[ShardTask]]:
    """The tasks of ``mine`` whose shard an earlier run left finished and intact
    (:func:`_existing`, ``digests``: what its manifest recorded), by file name, and the others,
    in order: those to synthesise."""
    outcome: Outcome = {}
    todo = []
    for t in mine:
        prev = _existing(out / t.name, cfg, digests.get(t.name), t)
        if prev is None:
            todo.append(t)
        else:
            outcome[t.name] = prev
    return outcome, todo


def _recorder(
    cfg: SynthConfig,
    kept_from: str,
    outcome: Outcome,
    seen: list[tuple[int, int]],
    upsampled: list[str],
    on_shard: Callable[[dict], None] | None,
) -> Callable[[dict], None]:
    """What is done with each synthesised shard's result, in this process: its info and
    skipped frames go into ``outcome``, each input size not in ``seen`` is added there and,
    where the resize stretches or upsamples it, logged (:func:`resize_note`), the shard goes
    into ``upsampled`` when an input was smaller than ``cfg.size``; then ``on_shard``."""

    def record(r: dict) -> None:
        outcome[r["task"].name] = (r["info"], r["skipped"])
        sizes = [tuple(s) for s in r.get("input_sizes", [])]
        for source in sizes:
            if source in seen:
                continue
            seen.append(source)
            note = resize_note(source, cfg.size, r["task"].split, kept_from)
            if note is not None:
                log.warning("%s", note)
        if any(_smaller(s, cfg.size) for s in sizes):
            upsampled.append(r["task"].name)
        if on_shard is not None:
            on_shard(r)

    return record


def _write_run_manifest(
    out: Path,
    cfg: SynthConfig,
    tasks: list[ShardTask],
    mine: list[ShardTask],
    outcome: Outcome,
    shard_index: int,
    num_shards: int,
) -> tuple[Path, list[ShardInfo], list[dict]]:
    """The run's manifest (a part manifest when ``num_shards`` > 1) listing the shards of
    ``mine`` and every skipped frame, in plan order whatever order the shards finished in;
    returns its path, the shards' infos and the skipped frames."""
    infos = [info for t in mine if (info := outcome[t.name][0]) is not None]
    skipped = skipped_lines(cfg) + [s for t in mine for s in outcome[t.name][1]]
    meta = {
        "dataset": cfg.dataset,
        "version": __version__,
        "config": json.loads(cfg.to_json()),
        "skipped": skipped,
    }
    if num_shards > 1:
        manifest = write_part_manifest(
            out,
            shard_index,
            num_shards,
            planned=[(t.name, t.split, t.start, t.stop) for t in tasks],
            tasks=[t.name for t in mine],
            shards=infos,
            skipped_by_task={t.name: outcome[t.name][1] for t in mine if outcome[t.name][1]},
            meta=meta,
        )
    else:
        manifest = write_manifest(out, infos, meta)
    return manifest, infos, skipped


def run(
    cfg: SynthConfig,
    out_dir: str | os.PathLike,
    workers: int = 1,
    progress: bool = True,
    scheduler: str | None = None,
    num_shards: int = 1,
    shard_index: int = 0,
    retries: int = 2,
    on_shard: Callable[[dict], None] | None = None,
):
    """Synthesise every shard of ``cfg`` into ``out_dir``, resuming finished ones.

    ``scheduler``: None = this machine (``workers`` processes); ``"local"`` = a Dask
    LocalCluster of ``workers`` processes; ``"tcp://HOST:PORT"`` = an existing Dask cluster
    (``retries``: how often a task that raised is resubmitted). ``num_shards`` /
    ``shard_index``: run only one part (see :func:`select`) and write its part manifest instead
    of ``manifest.json``. ``on_shard(result)`` is called in this process after each shard this
    call synthesised.

    ``cfg.size`` with a height of 0 keeps the aspect of the first frame (:func:`resolve_size`).
    Each distinct input size that the resize stretches or upsamples is logged once (a warning,
    :func:`resize_note`).

    Returns a summary dict (counts, seconds, frames per second, skipped frames, manifest path,
    the frame size, the distinct input sizes of the frames synthesised).
    """
    from tqdm import tqdm

    out = Path(out_dir)
    t0 = time.perf_counter()
    kept_from = ""
    if cfg.size[1] == 0:
        cfg = resolve_size(cfg)
        kept_from = f"{cfg.size[0]} x {cfg.size[1]}"
    if scheduler is None or scheduler == "local":  # remote Dask workers have their own memory
        check_memory(cfg.size, workers)
    tasks = plan(cfg)
    if not tasks:
        raise SynthesisError(
            f"nothing to synthesise: the {cfg.dataset} splits "
            f"{', '.join(cfg.resolved_splits())} list no frames"
        )
    mine = select(tasks, num_shards, shard_index)
    partial = num_shards > 1
    manifest_name = part_manifest_name(shard_index, num_shards) if partial else MANIFEST
    with FolderLock(out, (shard_index, num_shards) if partial else None) as lock:
        # Held to the end: temporary files left here are from runs that are gone, and no other run
        # writes into the folder meanwhile.
        _remove_temps(out, [t.name for t in mine] + [manifest_name])
        digests = _recorded_digests(out, [manifest_name, MANIFEST] if partial else [MANIFEST], cfg)
        outcome, todo = _sort_existing(mine, out, cfg, digests)
        total = sum(t.stop - t.start for t in mine)
        resumed = sum(t.stop - t.start for t in mine if t.name in outcome)
        bar = tqdm(
            total=total,
            initial=resumed,
            unit="frame",
            disable=not progress,
            desc=f"synth {cfg.dataset}" + (f" part {shard_index}/{num_shards}" if partial else ""),
        )

        upsampled: list[str] = []  # shards with an input smaller than cfg.size
        seen: list[tuple[int, int]] = []  # distinct input sizes, each warned about once
        record = _recorder(cfg, kept_from, outcome, seen, upsampled, on_shard)
        try:
            _execute(todo, cfg, out, workers, scheduler, retries, bar, record, lock)
        finally:
            bar.close()
        manifest, infos, skipped = _write_run_manifest(
            out, cfg, tasks, mine, outcome, shard_index, num_shards
        )
        # Workers that died mid-shard (a killed Dask worker, an OOM kill) leave temporary files; the
        # manifest never lists them, and now that every shard of this run is final they can go.
        _remove_temps(out, [t.name for t in mine])
        if total and not infos:
            first = skipped[0] if skipped else {}
            raise SynthesisError(
                f"every frame was skipped ({len(skipped)} of {total}), no shard written; first: "
                f"{first.get('file')}: {first.get('error')} (all of them in {manifest})"
            )
        seconds = time.perf_counter() - t0
        made = total - resumed
        return {
            "shards": len(infos),
            "clean": sum(i.n_clean for i in infos),
            "degraded": sum(i.n_degraded for i in infos),
            "skipped": len(skipped),
            "resumed_frames": resumed,
            "seconds": seconds,
            "frames_per_s": made / seconds if seconds > 0 else 0.0,
            "bytes": sum(i.bytes for i in infos),
            "manifest": str(manifest),
            "part": (shard_index, num_shards),
            "planned_shards": len(tasks),
            "upsampled_shards": len(upsampled),
            "size": cfg.size,
            "input_sizes": sorted(seen),
        }

"""frame -> depth -> parameters -> effects -> shard rows, over shards, with workers and resume.

A run is split into shard tasks (consecutive frames of one split). Every frame's seed depends only
on the run seed, the split and the frame's index, and every shard is written by one worker under
a temporary name and renamed when complete, so the output is byte-identical whatever the number
of workers, the order they finish in, or how often the run was interrupted and restarted.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from weathergen import __version__
from weathergen.datasets import DatasetError, build, default_splits
from weathergen.effects.compose import FrameRenderer
from weathergen.sampling import SamplingConfig, frame_seed, sample_variants, to_row
from weathergen.shards import ShardError, ShardInfo, ShardWriter, shard_info, write_manifest


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines a run's output (stored in every shard and the manifest)."""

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

    def resolved_splits(self) -> tuple[str, ...]:
        return self.splits if self.splits else default_splits(self.dataset)

    def to_json(self) -> str:
        d = asdict(self)
        d["root"] = str(Path(self.root).resolve()) if self.root else None
        d["splits"] = list(self.resolved_splits())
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


_DATASETS: dict = {}


def _dataset(cfg: SynthConfig, split: str):
    key = (cfg.to_json(), split)
    if key not in _DATASETS:
        _DATASETS[key] = build(cfg.dataset, cfg.root, split, cfg.size, **cfg.dataset_options)
    return _DATASETS[key]


def plan(cfg: SynthConfig) -> list[ShardTask]:
    """The shard tasks of a run (parses split lists; touches no image)."""
    tasks = []
    names = {}
    for split in cfg.resolved_splits():
        ds = _dataset(cfg, split)
        if ds.split in names:
            raise ValueError(
                f"splits {names[ds.split]!r} and {split!r} share the name {ds.split!r}"
            )
        names[ds.split] = split
        n = len(ds) if cfg.limit is None else min(len(ds), cfg.limit)
        for k, start in enumerate(range(0, n, cfg.shard_size)):
            tasks.append(ShardTask(ds.split, k, start, min(n, start + cfg.shard_size), split))
    return tasks


def render_frame(frame, cfg: SynthConfig, seed: int) -> tuple[list[np.ndarray], np.ndarray]:
    """All degraded variants of one frame and their parameter rows."""
    variants = sample_variants(cfg.sampling, seed)
    renderer = FrameRenderer(frame.image, frame.depth, frame.camera, cfg.refine_haze)
    images, rows = [], []
    for vp in variants:
        img, stats = renderer.render(vp)
        images.append(img)
        rows.append(to_row(vp, 0, stats["n_streaks"]))
    return images, np.stack(rows)


def synth_shard(task: ShardTask, cfg: SynthConfig, out_dir: Path, progress=None) -> dict:
    """Render and write one shard; returns its manifest entry and skipped frames."""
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
    try:
        for i in range(task.start, task.stop):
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
            seed = frame_seed(cfg.seed, task.split, i)
            images, rows = render_frame(frame, cfg, seed)
            if writer is None:
                attrs["camera"] = frame.camera.to_json()
                writer = ShardWriter(
                    out_dir / task.name,
                    cfg.size,
                    attrs,
                    lanes_shape=None if frame.lanes is None else frame.lanes.shape,
                    with_depth_gt=frame.depth_gt is not None,
                    compression=cfg.compression,
                )
            writer.add(frame, i, seed, images, rows)
            if progress is not None:
                progress(1)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is None:
        return {"task": task, "info": None, "skipped": skipped}
    writer.close(skipped)
    info, _ = shard_info(out_dir / task.name)
    return {"task": task, "info": info, "skipped": skipped}


def _existing(path: Path, cfg: SynthConfig) -> tuple[ShardInfo, list[dict]] | None:
    """A finished shard from an earlier run of the same configuration, or None."""
    if not path.is_file():
        return None
    import h5py

    try:
        with h5py.File(path, "r") as f:
            stored = f.attrs.get("config")
    except OSError:
        path.unlink()
        return None
    if stored != cfg.to_json():
        raise ShardError(
            f"{path}: written with a different configuration; use another --out folder or "
            "delete the old shards"
        )
    return shard_info(path)


_COUNTER = None


def _init_worker(counter) -> None:
    global _COUNTER
    _COUNTER = counter
    import cv2

    cv2.setNumThreads(1)


def _count(n: int) -> None:
    with _COUNTER.get_lock():
        _COUNTER.value += n


def _run_task(args) -> dict:
    task, cfg, out_dir = args
    return synth_shard(task, cfg, out_dir, progress=_count)


def run(cfg: SynthConfig, out_dir: str | os.PathLike, workers: int = 1, progress: bool = True):
    """Synthesise every shard of ``cfg`` into ``out_dir``, resuming finished ones.

    Returns a summary dict (counts, seconds, frames per second, skipped frames).
    """
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(".*.tmp-*"):
        stale.unlink()
    t0 = time.perf_counter()
    tasks = plan(cfg)
    done: dict[str, tuple[ShardInfo, list[dict]]] = {}
    todo = []
    for t in tasks:
        prev = _existing(out / t.name, cfg)
        if prev is None:
            todo.append(t)
        else:
            done[t.name] = prev
    total = sum(t.stop - t.start for t in tasks)
    resumed = sum(t.stop - t.start for t in tasks if t.name in done)
    bar = tqdm(
        total=total,
        initial=resumed,
        unit="frame",
        disable=not progress,
        desc=f"synth {cfg.dataset}",
    )
    results = []
    if workers <= 1 or len(todo) <= 1:
        for t in todo:
            results.append(synth_shard(t, cfg, out, progress=bar.update))
    else:
        ctx = mp.get_context("spawn")
        counter = ctx.Value("q", 0)
        with ctx.Pool(workers, initializer=_init_worker, initargs=(counter,)) as pool:
            pending = pool.imap_unordered(_run_task, [(t, cfg, out) for t in todo])
            seen = 0
            it = iter(pending)
            while True:
                try:
                    results.append(it.next(timeout=0.25))
                except mp.TimeoutError:
                    pass
                except StopIteration:
                    break
                with counter.get_lock():
                    now = counter.value
                bar.update(now - seen)
                seen = now
    bar.close()
    for r in results:
        if r["info"] is not None:
            done[r["task"].name] = (r["info"], r["skipped"])
    skipped = [s for r in results if r["info"] is None for s in r["skipped"]]
    infos = []
    for t in tasks:
        if t.name in done:
            infos.append(done[t.name][0])
            skipped += done[t.name][1]
    meta = {
        "dataset": cfg.dataset,
        "version": __version__,
        "config": json.loads(cfg.to_json()),
        "skipped": skipped,
    }
    write_manifest(out, infos, meta)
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
    }

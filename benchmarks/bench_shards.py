"""Shard compression: write and read MB/s and ratio per lossless filter, side by side.

The measurement behind the default (``zstd`` level 1), and the cost of the per-chunk Fletcher-32
checksum every shard dataset carries (throughput with / without it: "write x", "read x" < 1
means slower with it). Uses real frames (KITTI sample) when present, else demo scenes; one image
per chunk, as the writer stores them.

    python benchmarks/bench_shards.py [--images 24] [--repeat 3] [--levels]

``--levels`` adds the faster Zstd levels (negative levels, hdf5plugin) beside level 1 and LZ4,
all with the checksum and in turns: the size / speed trade of a faster compressor (issue 30).
``--writer`` times the real ShardWriter instead, per frame as ``weathergen synth`` writes it
(clean image, 4 degraded variants, depth, LiDAR depth_gt, rows) in shards of the synth's
default size: CPU ms of its appends, of its close (content digest, whole-file checksum, fsync)
and of ``shard_info`` (the manifest's SHA-256), and MB per frame, per codec and with HDF5's
default chunk cache beside the writer's none (:data:`~weathergen.shards.WRITE_CHUNK_CACHE`), in
turns; and the float32 depth planes with and without the byte shuffle before the codec.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
import time
from pathlib import Path

import h5py
import hdf5plugin
import numpy as np

from weathergen import shards
from weathergen.imageio import read_rgb, resize_rgb
from weathergen.shards import CHECKSUM, COMPRESSIONS, ShardWriter, compression_options, shard_info

REPO = Path(__file__).resolve().parents[1]
SIZE = (1024, 512)


def images(n: int) -> np.ndarray:
    root = Path(os.environ.get("WEATHERGEN_TEST_DATA", REPO.parent / "shared" / "data"))
    folder = root / "kitti_raw" / "2011_09_26"
    files = sorted(folder.glob("*/image_02/data/*.png"))[:n]
    if files:
        imgs = [resize_rgb(read_rgb(p), SIZE) for p in files]
    else:
        from weathergen.datasets.demo import DemoDataset

        ds = DemoDataset("test", SIZE, n_frames=n)
        imgs = [ds.load(i).image for i in range(n)]
    return np.stack(imgs), ("KITTI sample" if files else "demo scenes")


def _write_read(data: np.ndarray, path: Path, opts: dict) -> tuple[float, float]:
    """Seconds to write ``data`` image by image with ``opts``, and to read it back."""
    path.unlink(missing_ok=True)
    t = time.perf_counter()
    with h5py.File(path, "w") as f:
        ds = f.create_dataset(
            "x", shape=data.shape, dtype=data.dtype, chunks=(1, *data.shape[1:]), **opts
        )
        for i in range(len(data)):
            ds[i] = data[i]
    w = time.perf_counter() - t
    t = time.perf_counter()
    with h5py.File(path, "r") as f:
        for i in range(len(data)):
            f["x"][i]
    return w, time.perf_counter() - t


def measure(data: np.ndarray, path: Path, variants: list[dict], repeat: int) -> list[tuple]:
    """(compression ratio, best write s, best read s) per option set of ``variants``, run in
    turns (A B A B ...) so that a busy machine slows them alike."""
    best = [(np.inf, np.inf)] * len(variants)
    ratio = [0.0] * len(variants)
    for _ in range(repeat):
        for k, opts in enumerate(variants):
            w, r = _write_read(data, path, opts)
            best[k] = (min(best[k][0], w), min(best[k][1], r))
            ratio[k] = data.nbytes / path.stat().st_size
    return [(ratio[k], *best[k]) for k in range(len(variants))]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=24)
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    ap.add_argument("--levels", action="store_true", help="also faster Zstd levels vs LZ4")
    ap.add_argument("--writer", action="store_true", help="time the ShardWriter per frame")
    ap.add_argument("--frames", type=int, default=8, help="--writer: distinct frames")
    args = ap.parse_args()
    if args.writer:
        writer(args.frames, args.repeat)
        return
    data, source = images(args.images)
    raw_mb = data.nbytes / 1e6
    print(f"# Shard compression, {len(data)} RGB images {SIZE[0]}x{SIZE[1]} from {source}\n")
    print(
        "Without and with the per-chunk Fletcher-32 checksum the writer adds (CHECKSUM); "
        f"best of {args.repeat}, the two in turns.\n"
    )
    print(
        "| filter | ratio | write MB/s | read MB/s | ms per image write "
        "| write MB/s +fletcher32 | read MB/s +fletcher32 | write x | read x |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.h5"
        for name in COMPRESSIONS:
            codec = compression_options(name)
            (ratio, w, r), (_, wc, rc) = measure(
                data, path, [codec, {**codec, **CHECKSUM}], args.repeat
            )
            print(
                f"| {name} | {ratio:.2f} | {raw_mb / w:.0f} | {raw_mb / r:.0f} | "
                f"{1e3 * w / len(data):.1f} | {raw_mb / wc:.0f} | {raw_mb / rc:.0f} | "
                f"{w / wc:.2f} | {r / rc:.2f} |"
            )
        if args.levels:
            levels(data, path, args.repeat)


def levels(data: np.ndarray, path: Path, repeat: int) -> None:
    """Zstd levels 1 (the default), -1, -3, -7 and LZ4, all with the checksum, in turns."""
    names = ["zstd 1 (default)", "zstd -1", "zstd -3", "zstd -7", "lz4", "none"]
    variants = [
        {**dict(hdf5plugin.Zstd(clevel=level)), **CHECKSUM} for level in (1, -1, -3, -7)
    ] + [{**compression_options("lz4"), **CHECKSUM}, dict(CHECKSUM)]
    rows = measure(data, path, variants, repeat)
    base_ratio, base_w, _ = rows[0]
    print(f"\n### Faster compressors, with the checksum ({len(data)} images, best of {repeat})\n")
    print(
        "| filter | ratio | size x default | ms per image write | write ms saved per image "
        "| read MB/s |\n|---|---:|---:|---:|---:|---:|"
    )
    raw_mb = data.nbytes / 1e6
    for name, (ratio, w, r) in zip(names, rows, strict=True):
        print(
            f"| {name} | {ratio:.3f} | {base_ratio / ratio:.2f} | {1e3 * w / len(data):.1f} | "
            f"{1e3 * (base_w - w) / len(data):.1f} | {raw_mb / r:.0f} |"
        )


def writer_frames(n: int) -> tuple[list[tuple], str]:
    """``n`` frames as ``weathergen synth`` hands them to the writer: (frame, index, seed, the
    4 degraded variants, their parameter rows); the KITTI sample (LiDAR depth_gt) when present,
    else demo scenes."""
    from bench_synth import kitti_frames

    from weathergen.datasets.demo import DemoDataset
    from weathergen.pipeline import SynthConfig, render_frame
    from weathergen.sampling import frame_seed

    kitti = kitti_frames(n)
    ds = kitti if kitti is not None else DemoDataset("test", SIZE, n_frames=n)
    cfg = SynthConfig(dataset="demo")
    out = []
    for i in range(n):
        frame = ds.load(i)
        seed = frame_seed(0, "bench", i)
        out.append((frame, i, seed, *render_frame(frame, cfg, seed)))
    return out, "KITTI sample" if kitti is not None else "demo scenes"


@contextlib.contextmanager
def patched(cache: int | None, level: int | None):
    """The writer with chunk cache ``cache`` bytes (None: its own) and, given ``level``, that
    Zstd level for its ``zstd`` codec."""
    saved = shards.WRITE_CHUNK_CACHE, shards.compression_options
    if cache is not None:
        shards.WRITE_CHUNK_CACHE = cache
    if level is not None:
        shards.compression_options = lambda name: dict(hdf5plugin.Zstd(clevel=level))
    try:
        yield
    finally:
        shards.WRITE_CHUNK_CACHE, shards.compression_options = saved


def _write_shard(path: Path, frames: list[tuple], codec: str) -> tuple[float, float, float]:
    """CPU seconds (this thread) of the writer's appends of ``frames``, of its close and of
    :func:`~weathergen.shards.shard_info` on the result."""
    frame = frames[0][0]
    depth_gt = frame.depth_gt is not None
    w = ShardWriter(path, SIZE, {"split": "bench"}, with_depth_gt=depth_gt, compression=codec)
    t = time.thread_time()
    for args in frames:
        w.add(*args)
    add = time.thread_time() - t
    t = time.thread_time()
    w.close()
    close = time.thread_time() - t
    t = time.thread_time()
    shard_info(path)
    return add, close, time.thread_time() - t


def writer(n: int, repeat: int) -> None:
    """Markdown: the ShardWriter's CPU ms per frame (add, close, shard_info) and MB per frame,
    per variant, best of ``repeat`` rounds run in turns, in shards of the synth's default size
    (the ``n`` distinct frames over again); then :func:`depth_shuffle`."""
    from weathergen.pipeline import SynthConfig

    per_shard = SynthConfig(dataset="demo").shard_size
    frames, source = writer_frames(n)
    depth_shuffle(frames, repeat)
    frames = [frames[i % n] for i in range(per_shard)]
    variants = [
        ("zstd 1 (default)", "zstd", None, None),
        ("zstd 1, HDF5's default chunk cache (8 MiB)", "zstd", 8 << 20, None),
        ("zstd -3", "zstd", None, -3),
        ("lz4", "lz4", None, None),
        ("none", "none", None, None),
    ]
    best = [(np.inf,) * 3] * len(variants)
    size = [0] * len(variants)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeat):
            for k, (_, codec, cache, level) in enumerate(variants):
                path = Path(tmp) / f"bench-{r:05d}.h5"
                with patched(cache, level):
                    times = _write_shard(path, frames, codec)
                best[k] = tuple(min(a, b) for a, b in zip(best[k], times, strict=True))
                size[k] = path.stat().st_size
                path.unlink()
    print(f"# ShardWriter per frame, {source} {SIZE[0]}x{SIZE[1]}, {per_shard} frames a shard\n")
    print(f"CPU ms per frame (this thread), best of {repeat}, the variants in turns.\n")
    print(
        "| writer | add | close | shard_info | add + close + shard_info | MB per frame |\n"
        "|---|---:|---:|---:|---:|---:|"
    )
    for (name, *_), times, nbytes in zip(variants, best, size, strict=True):
        a, c, i = (1e3 * t / per_shard for t in times)
        mb = nbytes / per_shard / 1e6
        print(f"| {name} | {a:.1f} | {c:.1f} | {i:.1f} | {a + c + i:.1f} | {mb:.2f} |")


def depth_shuffle(frames: list[tuple], repeat: int) -> None:
    """Markdown: ratio and ms per plane of the float32 depth planes (dense ``depth``, sparse
    LiDAR ``depth_gt``) written with Zstd-1 and LZ4, with and without HDF5's byte shuffle,
    all with the checksum, in turns."""
    planes = {"depth": [f[0].depth for f in frames], "depth_gt": [f[0].depth_gt for f in frames]}
    print(f"## Depth planes: the byte shuffle before the codec (best of {repeat})\n")
    print("| dataset | filter | ratio | ms per plane write |\n|---|---|---:|---:|")
    names = ["zstd 1", "zstd 1 + shuffle", "lz4", "lz4 + shuffle"]
    variants = [
        {**compression_options(codec), **CHECKSUM, "shuffle": shuffle}
        for codec in ("zstd", "lz4")
        for shuffle in (False, True)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for name, rows in planes.items():
            if rows[0] is None:
                continue
            data = np.stack(rows).astype(np.float32)
            results = measure(data, Path(tmp) / "x.h5", variants, repeat)
            for label, (ratio, w, _) in zip(names, results, strict=True):
                print(f"| {name} | {label} | {ratio:.2f} | {1e3 * w / len(data):.2f} |")
    print()


if __name__ == "__main__":
    main()

"""Does memory stay flat over a long synthesis run? RSS after every shard, and its slope.

Runs the pipeline in this one process (``workers=1``: the loop a Dask worker or a pool worker
runs) over ``--frames`` demo frames, samples the resident set size after every shard and fits a
least-squares line to RSS against frames done. A leak shows as a slope that does not fall to
zero as the run gets longer; allocator noise and the first shards' warm-up (imports, caches,
HDF5 filter set-up) show in the start/end figures, which is why the slope is also given over
the second half of the run only.

    python benchmarks/bench_memory.py [--frames 1000] [--size 256x128] [--shard-size 32]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from weathergen.pipeline import SynthConfig, run


def rss_mb() -> float:
    """Resident set size of this process in MB (psutil, else /proc/self/status)."""
    try:
        import psutil

        return psutil.Process().memory_info().rss / 1e6
    except ImportError:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024 / 1e6
    raise RuntimeError("cannot read the resident set size on this platform")


def slope_per_1000(frames: np.ndarray, rss: np.ndarray) -> float:
    """Least-squares slope of RSS (MB) against frames, in MB per 1,000 frames."""
    if len(frames) < 2:
        return float("nan")
    return float(np.polyfit(frames, rss, 1)[0] * 1000)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--size", default="256x128", help="WIDTHxHEIGHT")
    ap.add_argument("--shard-size", type=int, default=32)
    ap.add_argument("--out", help="output folder (default: a temporary one, deleted after)")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.lower().split("x"))
    cfg = SynthConfig(
        dataset="demo",
        splits=("train",),
        size=(w, h),
        shard_size=args.shard_size,
        dataset_options={"n_frames": args.frames},
    )
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_memory_"))
    frames, rss = [0], [rss_mb()]

    def sample(result: dict) -> None:
        t = result["task"]
        frames.append(frames[-1] + t.stop - t.start)
        rss.append(rss_mb())

    t0 = time.perf_counter()
    try:
        summary = run(cfg, out, workers=1, progress=False, on_shard=sample)
    finally:
        if not args.out:
            shutil.rmtree(out, ignore_errors=True)
    seconds = time.perf_counter() - t0
    f, r = np.array(frames, float), np.array(rss)
    half = f >= f[-1] / 2
    print(
        f"# bench_memory: {args.frames} demo frames at {w}x{h}, shard size {args.shard_size}, "
        f"one process ({platform.python_implementation()} {platform.python_version()}, "
        f"{os.cpu_count()} CPUs)"
    )
    print(
        f"frames {int(f[-1])}, shards {summary['shards']}, {seconds:.0f} s "
        f"({f[-1] / seconds:.1f} frames/s)"
    )
    print(f"RSS before the run  {r[0]:8.1f} MB")
    print(f"RSS after shard 1   {r[1]:8.1f} MB")
    print(f"RSS at the end      {r[-1]:8.1f} MB  (peak {r.max():.1f} MB)")
    for label, keep in (("all shards after the first", slice(1, None)), ("second half", half)):
        print(f"slope, {label:28s} {slope_per_1000(f[keep], r[keep]):+8.2f} MB/1000 frames")


if __name__ == "__main__":
    main()

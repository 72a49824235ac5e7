"""Shard compression: write and read MB/s and ratio per lossless filter, side by side.

The measurement behind the default (``zstd`` level 1). Uses real frames (KITTI sample) when
present, else demo scenes; one image per chunk, as the writer stores them.

    python benchmarks/bench_shards.py [--images 24]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from weathergen.imageio import read_rgb, resize_rgb
from weathergen.shards import COMPRESSIONS, compression_options

REPO = Path(__file__).resolve().parents[1]
SIZE = (1024, 512)


def images(n: int) -> np.ndarray:
    folder = REPO.parent / "shared" / "data" / "kitti_raw" / "2011_09_26"
    files = sorted(folder.glob("*/image_02/data/*.png"))[:n]
    if files:
        imgs = [resize_rgb(read_rgb(p), SIZE) for p in files]
    else:
        from weathergen.datasets.demo import DemoDataset

        ds = DemoDataset("test", SIZE, n_frames=n)
        imgs = [ds.load(i).image for i in range(n)]
    return np.stack(imgs), ("KITTI sample" if files else "demo scenes")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=24)
    args = ap.parse_args()
    data, source = images(args.images)
    raw_mb = data.nbytes / 1e6
    print(f"# Shard compression, {len(data)} RGB images {SIZE[0]}x{SIZE[1]} from {source}\n")
    print("| filter | ratio | write MB/s | read MB/s | ms per image write |")
    print("|---|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for name in COMPRESSIONS:
            path = Path(tmp) / f"{name}.h5"
            t = time.perf_counter()
            with h5py.File(path, "w") as f:
                ds = f.create_dataset(
                    "x",
                    shape=data.shape,
                    dtype="u1",
                    chunks=(1, *data.shape[1:]),
                    **compression_options(name),
                )
                for i in range(len(data)):
                    ds[i] = data[i]
            w = time.perf_counter() - t
            t = time.perf_counter()
            with h5py.File(path, "r") as f:
                for i in range(len(data)):
                    f["x"][i]
            r = time.perf_counter() - t
            ratio = data.nbytes / path.stat().st_size
            print(
                f"| {name} | {ratio:.2f} | {raw_mb / w:.0f} | {raw_mb / r:.0f} | "
                f"{1e3 * w / len(data):.1f} |"
            )


if __name__ == "__main__":
    main()

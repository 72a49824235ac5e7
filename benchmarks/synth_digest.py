"""SHA-256 of everything synthesis computes, to check that a speed-up changed no byte.

For each frame (the shared KITTI drive with its LiDAR, the TuSimple sample through the
monocular prior, and demo scenes) the digest covers the clean image, the dense depth, the
sparse LiDAR map and the four degraded variants of ``render_frame`` with their parameter rows.
Run it on two trees and compare the lines:

    PYTHONPATH=/work/main python benchmarks/synth_digest.py > before.txt
    PYTHONPATH=.          python benchmarks/synth_digest.py > after.txt && diff before.txt after.txt
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("WEATHERGEN_TEST_DATA", REPO.parent / "shared" / "data"))
if not DATA.is_dir():
    DATA = Path("/work/shared/data")


def digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if a is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def datasets(n: int, size: tuple[int, int]):
    from weathergen.datasets.demo import DemoDataset

    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_synth import kitti_frames, tusimple_frames

    out = []
    kitti = kitti_frames(n)
    if kitti is not None:
        out.append(("kitti", kitti))
    tus = tusimple_frames()
    if tus is not None:
        out.append(("tusimple", tus))
    out.append(("demo", DemoDataset("test", size, n_frames=n)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=4)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from weathergen.pipeline import SynthConfig, render_frame
    from weathergen.sampling import frame_seed

    for name, ds in datasets(args.frames, (1024, 512)):
        for i in range(min(args.frames, len(ds))):
            f = ds.load(i)
            images, rows = render_frame(f, SynthConfig(dataset="demo"), frame_seed(0, name, i))
            print(
                f"{name} {i} frame {digest(f.image, f.depth, f.depth_gt)} "
                f"variants {' '.join(digest(im) for im in images)} rows {digest(rows)}",
                flush=True,
            )


if __name__ == "__main__":
    main()

"""Synthesis speed per 1024 x 512 image: each effect, end to end with the HDF5 write, and peers.

Prints a Markdown table, side by side in one run (ratios are what to compare: this machine is
noisy). Peers: albumentations' RandomRain + RandomFog + Spatter chain on the same images, when
albumentations is installed (``make bench-synth`` installs it). Frames come from the KITTI sample
in ../shared/data when present (LiDAR depth), else from the demo scenes.

    python benchmarks/bench_synth.py [--frames 6] [--repeat 3] [--out benchmarks/synth.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from weathergen.datasets.demo import DemoDataset
from weathergen.effects.drops import apply_drops, sample_geometry, trace_drops
from weathergen.effects.haze import GuidedFilter, haze
from weathergen.effects.rain import rain_layer, rain_streaks
from weathergen.effects.util import to_float
from weathergen.pipeline import SynthConfig, render_frame
from weathergen.sampling import SamplingConfig, frame_seed, sample_variants
from weathergen.shards import ShardWriter

SIZE = (1024, 512)
REPO = Path(__file__).resolve().parents[1]
EIGEN_ZHOU_FRAMES = 39_810 + 4_424


def kitti_frames(n: int):
    """KITTI sample frames with LiDAR depth, or None when the sample data is absent."""
    root = Path(os.environ.get("WEATHERGEN_TEST_DATA", REPO.parent / "shared" / "data"))
    root = root / "kitti_raw"
    drive = root / "2011_09_26" / "2011_09_26_drive_unknownA_sync" / "image_02" / "data"
    if not drive.is_dir():
        return None
    try:
        from weathergen.datasets.kitti import KittiDataset
    except ImportError:
        return None
    split = Path(tempfile.mkdtemp()) / "bench_split.txt"
    split.write_text(
        "".join(f"2011_09_26/2011_09_26_drive_unknownA_sync {i} l\n" for i in range(n))
    )
    ds = KittiDataset(str(root), split=str(split), size=SIZE)
    return ds


def timeit(fn, repeat: int) -> float:
    """Median milliseconds of ``fn()`` over ``repeat`` runs (after one warm-up)."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def albumentations_chain():
    try:
        import albumentations as A
    except ImportError:
        return None, None
    chain = A.Compose(
        [
            A.RandomRain(p=1.0),
            A.RandomFog(p=1.0),
            A.Spatter(mode="rain", p=1.0),
        ]
    )
    return chain, A.__version__


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "synth.json"))
    args = ap.parse_args()
    cv2.setNumThreads(1)

    ds = kitti_frames(args.frames)
    source = "KITTI sample (LiDAR depth)" if ds is not None else "demo scenes"
    if ds is None:
        ds = DemoDataset("test", SIZE, n_frames=args.frames)
    t = time.perf_counter()
    frames = [ds.load(i) for i in range(min(args.frames, len(ds)))]
    load_ms = 1e3 * (time.perf_counter() - t) / len(frames)
    cfg = SamplingConfig()

    rows: dict[str, list[float]] = {}

    def add(name: str, ms: float) -> None:
        rows.setdefault(name, []).append(ms)

    chain, alb_version = albumentations_chain()

    def bench_frame(i: int, f) -> None:
        vps = sample_variants(cfg, frame_seed(0, "bench", i), f.camera)
        light, heavy = vps[0], vps[2]
        dist = f.camera.ray_distance(f.depth)
        img = to_float(f.image)
        guide = GuidedFilter(f.image)
        add("haze (exact formula)", timeit(lambda: haze(img, dist, 0.02, 0.85), args.repeat))
        add(
            "haze + guided-filter refinement",
            timeit(lambda: haze(img, dist, 0.02, 0.85, refine=GuidedFilter(f.image)), args.repeat),
        )
        add(
            "haze refinement, guide reused",
            timeit(lambda: haze(img, dist, 0.02, 0.85, refine=guide), args.repeat),
        )
        for label, vp in (("light", light), ("heavy", heavy)):
            r = vp.rain
            add(
                f"rain streaks, {label} (sampled rate)",
                timeit(
                    lambda r=r: rain_streaks(
                        img,
                        dist,
                        f.camera,
                        r.rate_mm_h,
                        r.angle_deg,
                        np.random.default_rng(r.seed),
                        exposure_s=r.exposure_s,
                    ),
                    args.repeat,
                ),
            )
        d = vps[0].drops

        def trace(d=d):
            g = sample_geometry(
                f.camera,
                np.random.default_rng(d.seed),
                d.n_drops,
                d.glass_distance_m,
                d.radius_mm,
                d.contact_angle_deg,
            )
            return trace_drops(f.camera, g, d.glass_distance_m, d.background_m)

        layer = trace()
        add("lens drops: trace (once per frame)", timeit(trace, args.repeat))
        add("lens drops: apply (per variant)", timeit(lambda: apply_drops(img, layer), args.repeat))

        def frame_all(f=f, i=i):
            return render_frame(f, SynthConfig(dataset="demo"), frame_seed(0, "bench", i))

        add("all effects, 4 variants, per degraded image", timeit(frame_all, args.repeat) / 4)
        alpha_only = lambda: rain_layer(f.camera, dist, 60.0, 10.0, np.random.default_rng(0))  # noqa: E731
        add("rain layer only (60 mm/h)", timeit(alpha_only, args.repeat))
        if chain is not None:
            add(
                f"albumentations {alb_version} RandomRain+RandomFog+Spatter",
                timeit(lambda: chain(image=f.image)["image"], args.repeat),
            )

    for i, f in enumerate(frames):
        bench_frame(i, f)

    # End to end including the HDF5 write (Zstd-1), per degraded image.
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        writer = ShardWriter(
            Path(tmp) / "bench.h5",
            SIZE,
            {"split": "bench"},
            with_depth_gt=frames[0].depth_gt is not None,
        )
        for i, f in enumerate(frames):
            seed = frame_seed(0, "bench", i)
            images, prow = render_frame(f, SynthConfig(dataset="demo"), seed)
            writer.add(f, i, seed, images, prow)
        writer.close()
        e2e = 1e3 * (time.perf_counter() - t) / (4 * len(frames))
        mb = (Path(tmp) / "bench.h5").stat().st_size / 1e6
    add("end to end incl. HDF5 write, per degraded image", e2e)
    per_frame_s = (load_ms + 4 * e2e) / 1e3
    hours_1 = EIGEN_ZHOU_FRAMES * per_frame_s / 3600
    hours_2 = hours_1 / 1.35  # two workers on this CPU: ~1.35x (two threads share one core)

    peer_key = next((k for k in rows if k.startswith("albumentations")), None)
    peer = float(np.mean(rows[peer_key])) if peer_key else None
    print(
        f"# weathergen synthesis benchmark ({platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, 1 thread)\n"
    )
    print(
        f"Frames: {len(frames)} x {SIZE[0]}x{SIZE[1]} from {source}; "
        f"load + depth {load_ms:.1f} ms/frame; shard {mb:.1f} MB.\n"
    )
    print("| step | ms per image | x peer chain |\n|---|---:|---:|")
    for k, v in rows.items():
        ratio = f"{np.mean(v) / peer:.2f}" if peer else "-"
        print(f"| {k} | {np.mean(v):.1f} | {ratio} |")
    print(
        f"\nProjection, KITTI eigen_zhou ({EIGEN_ZHOU_FRAMES} frames x 4 variants): "
        f"{hours_1:.2f} h on 1 worker, ~{hours_2:.2f} h with --workers 2 "
        f"(load+depth {load_ms:.0f} ms + 4 x {e2e:.0f} ms per frame)."
    )
    Path(args.out).write_text(
        json.dumps(
            {
                "source": source,
                "frames": len(frames),
                "load_ms": load_ms,
                "rows": {k: float(np.mean(v)) for k, v in rows.items()},
                "kitti_projection_h": {"workers_1": hours_1, "workers_2": hours_2},
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
